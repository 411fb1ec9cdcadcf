"""``python -m flowswarm ...``: the same as the ``flowswarm`` command."""

import sys

from flowswarm.cli import main

sys.exit(main())
