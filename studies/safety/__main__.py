"""``python -m studies.safety``."""

import sys

from studies.safety.study import main

sys.exit(main())
