"""``python -m tuner``: the ``gait-tuner`` command (see :mod:`tuner.cli`)."""

import sys

from tuner.cli import main

sys.exit(main())
