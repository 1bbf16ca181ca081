import sys

from afmsim.cli import main

sys.exit(main())
