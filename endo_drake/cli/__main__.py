"""`python -m endo_drake.cli`: the `endo-drake` command."""

import sys

from endo_drake.cli import main

sys.exit(main())
