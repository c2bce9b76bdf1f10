"""``python -m s2r_sysid``: the ``s2r-sysid`` command."""

import sys

from s2r_sysid.cli import main

if __name__ == "__main__":
    sys.exit(main())
