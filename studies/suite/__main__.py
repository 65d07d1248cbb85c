"""``python -m studies.suite``."""

import sys

from studies.suite.cli import main

sys.exit(main())
