import sys

from slam_cli import main

sys.exit(main())
