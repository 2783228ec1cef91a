"""`endo-drake diagram`: a picture of the closed loop's Drake diagram (Graphviz), as Drake's
examples/hardware_sim offers with --graphviz.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from endo_drake.cli.common import (
    ORACLE_CHOICES,
    PLANT_CHOICES,
    add_scenario_args,
    count,
    scenario_from_args,
)


def _cmd_diagram(args: argparse.Namespace) -> int:
    from endo_drake.diagram import MakeClosedLoop
    from endo_drake.graphviz import FORMATS, write_diagram
    out = Path(args.out)
    if out.suffix.lower() not in FORMATS:
        raise ValueError(f"--out {out}: the file must end in {', '.join(FORMATS)}")
    scenario = scenario_from_args(args)
    oracle = None if args.oracle == "none" else args.oracle
    if args.plant == "ideal" and oracle is None:
        raise ValueError("--plant ideal has no cameras: use it with --oracle")
    if args.hardware and args.plant != "arm":
        raise ValueError("--hardware drives the arm: leave --plant out")
    segment = None
    if oracle is None:  # the picture does not need the U-Net's weights
        def segment(bgr):
            raise RuntimeError("the diagram's segmenter is not run")
    loop = MakeClosedLoop(scenario, hardware=args.hardware, oracle=oracle, plant=args.plant,
                          segment=segment)
    drawn = loop.diagram
    if args.system is not None:
        names = [s.get_name() for s in loop.diagram.GetSystems()]
        if args.system not in names:
            raise ValueError(f"--system {args.system}: the closed loop has no such system; it "
                             f"has {', '.join(names)}")
        drawn = loop.diagram.GetSubsystemByName(args.system)
    write_diagram(drawn, out, max_depth=args.depth)
    what = "the closed loop" if args.system is None else f"the closed loop's {args.system}"
    print(f"{out}: {what} ({'hardware station' if args.hardware else args.plant}, "
          f"{oracle or 'vision'}), depth {args.depth}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `diagram`."""
    dg = subparsers.add_parser(
        "diagram", help="draw the closed loop's Drake diagram (Graphviz: SVG, PNG or DOT)",
        description="Build the closed loop (the station, the controller, the recorder) as "
                    "`simulate` or `hardware` would and write its Drake diagram: --out "
                    "FILE.svg or FILE.png (drawn by Graphviz's dot, or graphviz-pure's) or "
                    "FILE.dot (the DOT text). Runs nothing.")
    add_scenario_args(dg)
    dg.add_argument("--out", required=True, help="FILE.svg, FILE.png or FILE.dot")
    dg.add_argument("--hardware", action="store_true",
                    help="the hardware station (LCM link and camera) with the simulated robot "
                         "driver, instead of the simulated station")
    dg.add_argument("--oracle", nargs="?", const="oracle-2d", choices=ORACLE_CHOICES,
                    default="none", help="an oracle controller instead of the vision stages")
    dg.add_argument("--plant", choices=PLANT_CHOICES, default="arm",
                    help="the simulated plant (default: %(default)s)")
    dg.add_argument("--system", default=None, metavar="NAME",
                    help="draw only this system of the loop, e.g. controller or station")
    dg.add_argument("--depth", type=count(0, 20), default=1,
                    help="levels of diagrams drawn open, from the one drawn (default: "
                         "%(default)s: its own systems, subdiagrams closed)")
    dg.set_defaults(func=_cmd_diagram)
