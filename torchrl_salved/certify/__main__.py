"""``python -m torchrl_salved.certify``: the same as ``salved-certify``."""

import sys

from torchrl_salved.certify.cli import main

sys.exit(main())
