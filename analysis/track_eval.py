"""`endo-drake track` against clicked tips: EndoVis'15 videos and the dVRK stereo pairs.

    python analysis/track_eval.py --data VIDEO_OR_DVRK_FOLDER [--weights F] [--out DIR]

is `endo-drake evaluate track`; the study itself is endo_drake/analysis/track_eval.py.
"""

import sys

from endo_drake.cli import main

if __name__ == "__main__":
    sys.exit(main(["evaluate", "track", *sys.argv[1:]]))
