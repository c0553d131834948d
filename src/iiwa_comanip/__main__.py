"""``python -m iiwa_comanip`` is the console script."""

import sys

from iiwa_comanip.cli import main

sys.exit(main())
