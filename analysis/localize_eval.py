"""The tooltip localizer on synthetic and real masks.

    python analysis/localize_eval.py [--out DIR] [--frames N] [--figures analysis/figures]

is `endo-drake analyze localize`; the study itself is endo_drake/analysis/localize_eval.py.
"""

import sys

from endo_drake.cli import main

if __name__ == "__main__":
    sys.exit(main(["analyze", "localize", *sys.argv[1:]]))
