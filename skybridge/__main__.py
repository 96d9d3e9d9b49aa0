"""``python -m skybridge``: the ``skybridge`` command, for child processes and tests."""

import sys

from skybridge.cli import main

sys.exit(main())
