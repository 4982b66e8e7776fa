"""``python -m rotorswarm.cli``: the command line."""

import sys

from rotorswarm.cli import main

sys.exit(main())
