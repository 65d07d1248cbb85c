"""``python -m studies.gpi_refinement``."""

import sys

from studies.gpi_refinement.study import main

sys.exit(main())
