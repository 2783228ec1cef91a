"""The paper's Fig. "vs_methods": the five servo laws on the 30 deg oblique endoscope.

    python analysis/vs_methods.py [--out DIR] [--scenario NAME] [--set KEY=VALUE] ...

is `endo-drake analyze vs-methods`; the study itself is endo_drake/analysis/vs_methods.py.
"""

import sys

from endo_drake.cli import main

if __name__ == "__main__":
    sys.exit(main(["analyze", "vs-methods", *sys.argv[1:]]))
