"""``python -m mtr_kinematic.forks check ...`` (:mod:`.check`)."""

import sys

from .check import main

if __name__ == "__main__":
    sys.exit(main())
