import sys

from slam_core.cli import main

sys.exit(main())
