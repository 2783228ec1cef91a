"""Delay, stiffness, gain and rate: where the loop is stable and how it tracks.

    python analysis/delay_stiffness.py [--quick] [--json FILE] [--figures analysis/figures]

is `endo-drake analyze stability`; the study itself is endo_drake/analysis/delay_stiffness.py.
"""

import sys

from endo_drake.cli import main

if __name__ == "__main__":
    sys.exit(main(["analyze", "stability", *sys.argv[1:]]))
