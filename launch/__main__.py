"""python -m launch: the `falconet` command (launch.cli)."""

import sys

from launch.cli import main

sys.exit(main())
