"""``python -m fuseseg ...``: the same command line as the ``fuseseg`` console script (torchrun uses this)."""

import sys

from fuseseg.cli import main

if __name__ == "__main__":
    sys.exit(main())
