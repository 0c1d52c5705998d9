"""``python -m training.benchmarl``: see :mod:`training.benchmarl.run`."""

import sys

from training.benchmarl.run import main

if __name__ == "__main__":
    sys.exit(main())
