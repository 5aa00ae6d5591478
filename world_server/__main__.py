"""python -m world_server: the world-server process (see world_server.server)."""

import sys

from world_server.server import main

sys.exit(main())
