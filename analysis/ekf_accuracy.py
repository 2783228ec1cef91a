"""The tip EKF against raw stereo triangulation.

    python analysis/ekf_accuracy.py [--out DIR] [--seeds N] [--duration S]

is `endo-drake analyze ekf`; the study itself is endo_drake/analysis/ekf_accuracy.py.
"""

import sys

from endo_drake.cli import main

if __name__ == "__main__":
    sys.exit(main(["analyze", "ekf", *sys.argv[1:]]))
