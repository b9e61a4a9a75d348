"""``python -m railsim``: the command line (the ``railsim`` console script)."""

import sys

from railsim.cli import main

sys.exit(main())
