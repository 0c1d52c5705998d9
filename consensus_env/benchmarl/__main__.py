"""``python -m consensus_env.benchmarl``: see :mod:`consensus_env.benchmarl.run`."""

import sys

from consensus_env.benchmarl.run import main

if __name__ == "__main__":
    sys.exit(main())
