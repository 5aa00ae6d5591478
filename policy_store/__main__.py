"""python -m policy_store: the policy-store process (see policy_store.service)."""

import sys

from policy_store.service import main

sys.exit(main())
