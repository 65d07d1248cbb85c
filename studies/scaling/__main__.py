"""``python -m studies.scaling``."""

import sys

from studies.scaling.study import main

sys.exit(main())
