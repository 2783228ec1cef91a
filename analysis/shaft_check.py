"""Does a shaft's apparent width agree with its stereo disparity? (the 50 real dVRK pairs)

    python analysis/shaft_check.py [--figure analysis/figures/shaft_width_dvrk.png]

The study itself is endo_drake/analysis/shaft_check.py.
"""

import sys

from endo_drake.analysis.shaft_check import main

if __name__ == "__main__":
    sys.exit(main())
