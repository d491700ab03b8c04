"""`python -m cellrt.cli`: the same command line as `cellrt`."""

import sys

from cellrt.cli import main

sys.exit(main())
