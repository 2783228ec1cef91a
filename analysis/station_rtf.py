"""The simulated station: real-time factor, RCM at the speed limit, a rendered picture.

    python analysis/station_rtf.py [--out DIR] [--figures analysis/figures]

is `endo-drake analyze station`; the study itself is endo_drake/analysis/station_rtf.py.
"""

import sys

from endo_drake.cli import main

if __name__ == "__main__":
    sys.exit(main(["analyze", "station", *sys.argv[1:]]))
