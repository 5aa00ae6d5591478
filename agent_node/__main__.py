"""python -m agent_node: one agent process (see agent_node.node)."""

import sys

from agent_node.node import main

sys.exit(main())
