"""``python -m agent --id K ...``: the same as ``flowswarm agent``."""

import sys

from agent.cli import main

sys.exit(main())
