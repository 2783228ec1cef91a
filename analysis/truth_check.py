"""Is a video's truth what its frames show? (EndoVis'15 layout and a `track` run on it.)

    python analysis/truth_check.py --data SET --track RUN [--figure FILE --side left --rows ...]

The study itself is endo_drake/analysis/truth_check.py.
"""

import sys

from endo_drake.analysis.truth_check import main

if __name__ == "__main__":
    sys.exit(main())
