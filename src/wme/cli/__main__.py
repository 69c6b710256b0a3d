"""``python -m wme.cli``: the same as the ``wme`` console script."""

import sys

from wme.cli.main import main

sys.exit(main())
