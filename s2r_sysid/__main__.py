"""``python -m s2r_sysid``: the command line."""

import sys

from s2r_sysid.cli import main

sys.exit(main())
