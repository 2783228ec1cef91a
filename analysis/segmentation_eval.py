"""The segmenter on held-out synthetic and real frames, and its speed.

    python analysis/segmentation_eval.py --synthetic DIR [--weights F] [--figures DIR]

is `endo-drake analyze segmentation`; the study itself is endo_drake/analysis/segmentation_eval.py.
"""

import sys

from endo_drake.cli import main

if __name__ == "__main__":
    sys.exit(main(["analyze", "segmentation", *sys.argv[1:]]))
