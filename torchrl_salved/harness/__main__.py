"""``python -m torchrl_salved.harness``: the same as ``salved-bench``."""

import sys

from torchrl_salved.harness.cli import main

sys.exit(main())
