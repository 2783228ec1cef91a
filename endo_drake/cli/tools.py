"""`endo-drake bench` (the stages' timings) and `endo-drake instruct` (what an
instruction phrase becomes).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _cmd_bench(args: argparse.Namespace) -> int:
    from endo_drake import bench
    try:
        bench.main(Path(args.json) if args.json else None, repeats=args.repeats,
                   quick=args.quick, device=args.device, only=args.stage or None)
    except (RuntimeError, ValueError) as e:
        print(f"endo-drake bench: {e}", file=sys.stderr)
        return 1
    return 0


def _cmd_instruct(args: argparse.Namespace) -> int:
    from endo_drake.supervision import InstructionError, accepted_phrases, parse_instruction
    if args.list:
        print("\n".join(accepted_phrases()))
        return 0
    if not args.phrase:
        print("endo-drake instruct: give a phrase, or --list", file=sys.stderr)
        return 2
    try:
        print(parse_instruction(" ".join(args.phrase)))
    except InstructionError as e:
        print(f"endo-drake: {e}", file=sys.stderr)
        return 2
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench` and `instruct`."""
    bn = subparsers.add_parser(
        "bench", help="time each stage (median, p90, max, peak memory)",
        description="Benchmarks of every stage (preprocessing, segmentation, mask -> tips, "
                    "stereo, EKF, servo, the whole frame -> 3D measurement path, the closed "
                    "loop with vision and with oracles, the robot link) and of the naive "
                    "baselines they are compared to, each stage in its own process. Prints "
                    "the machine and a table; --json writes {stage: {median_s, p90_s, max_s, "
                    "peak_rss_mb}} and the table beside it (.md). Exit code 1 when a stage "
                    "fails or its output is wrong.")
    bn.add_argument("--json", help="write the results to this JSON file")
    bn.add_argument("--repeats", type=int, default=200, help="timed runs per stage")
    bn.add_argument("--quick", action="store_true",
                    help="few repetitions and short closed loops: checks that every stage "
                         "runs (CI); the timings are not figures")
    bn.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                    help="torch device of the segmentation stages (cuda: left and right as "
                         "one batch)")
    bn.add_argument("--stage", action="append", default=[],
                    help="run only this stage (repeatable)")
    bn.set_defaults(func=_cmd_bench)

    instruct = subparsers.add_parser(
        "instruct", help="parse an AIT instruction phrase (e.g. \"zoom to 6 cm\")",
        description="Show the typed instruction a phrase becomes, or list the accepted phrases.")
    instruct.add_argument("phrase", nargs="*", help="the words of the instruction")
    instruct.add_argument("--list", action="store_true", help="list the accepted phrases")
    instruct.set_defaults(func=_cmd_instruct)
