"""NCC stereo on the real dVRK pairs.

    python analysis/stereo_dvrk.py [--out DIR] [--window PX]

is `endo-drake analyze stereo`; the study itself is endo_drake/analysis/stereo_dvrk.py.
"""

import sys

from endo_drake.cli import main

if __name__ == "__main__":
    sys.exit(main(["analyze", "stereo", *sys.argv[1:]]))
