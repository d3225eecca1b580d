"""`python -m matview ...`: the `matview` command."""

import sys

from matview.cli import main

sys.exit(main())
