"""`python -m scflow2 <command>`: the same command line as `scflow2`."""

import sys

from .cli import main

sys.exit(main())
