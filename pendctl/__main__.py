import sys

from pendctl.cli.main import main

sys.exit(main())
