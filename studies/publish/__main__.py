import sys

from studies.publish.cli import main

sys.exit(main())
