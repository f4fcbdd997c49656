"""``python -m torchrl_salved.train``: the same as ``salved-train``."""

import sys

from torchrl_salved.train.cli import main

sys.exit(main())
