"""``python -m masq_deploy.cli``."""

import sys

from masq_deploy.cli import main

sys.exit(main())
