"""``python -m grt ...`` == ``grt ...`` (also the torchrun entry: ``torchrun -m grt train ...``)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
