"""``python -m agent --id K ...``: the same as ``flowswarm agent``."""

import os
import sys

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")  # as flowswarm does: see flowswarm/__init__.py

from agent.cli import main  # noqa: E402

sys.exit(main())
