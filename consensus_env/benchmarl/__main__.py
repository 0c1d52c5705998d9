"""``python -m consensus_env.benchmarl``: see :mod:`consensus_env.benchmarl.run`."""

import sys

from consensus_env.benchmarl.run import main

sys.exit(main())
