"""The `endo-drake` command line: one subcommand per job.

`build_parser()` gathers the subcommands from one module per group of jobs, each with a
`register(subparsers)` that adds its subcommands and the functions they run:

    analyze      the studies (figures and tables)
    tools        bench, instruct
    perception   localize, track, calibrate
    training     dataset, train, evaluate
    loop         simulate, hardware, sweep, campaign (the closed loop)
    diagram      diagram (a picture of the closed loop's Drake diagram)
    scenarios    scenario show, scenario list

`common` holds what they share (scenario and output options, option types, the output
folder check, the progress bar). `main()` is the console script's entry point.
"""

from __future__ import annotations

import argparse
import signal
import sys

from endo_drake import __version__
from endo_drake.cli import analyze, diagram, loop, perception, scenarios, tools, training
from endo_drake.cli.common import check_output_folder
from endo_drake.scenario import ScenarioError

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `endo-drake`."""
    parser = argparse.ArgumentParser(
        prog="endo-drake",
        description="Autonomous robotic endoscope control (Drake). Each subcommand has --help.")
    parser.add_argument("--version", action="version", version=f"endo-drake {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    # in the order of `endo-drake --help`
    for group in (analyze, tools, perception, training, loop, diagram, scenarios):
        group.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `endo-drake` console script."""
    args = build_parser().parse_args(argv)
    previous = _stop_on_sigterm()
    try:
        # output folders are checked before the job runs, not when it writes at its end
        if getattr(args, "out_is_folder", False):
            check_output_folder(args.out, "--out")
        if getattr(args, "record", None) is not None:
            check_output_folder(args.record, "--record")
        return args.func(args)
    except ScenarioError as e:
        print(f"endo-drake: scenario error: {e}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, ConnectionError) as e:  # bad inputs, a scheduler
        print(f"endo-drake {args.command}: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # a missing or corrupt weights file (without importing torch
        # here: a WeightsError comes only from the module once it is loaded)
        segmentation = sys.modules.get("endo_drake.vision.segmentation")
        if segmentation is None or not isinstance(e, segmentation.WeightsError):
            raise
        print(f"endo-drake {args.command}: {e}", file=sys.stderr)
        return 2
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _stop_on_sigterm():
    """SIGTERM (what `timeout`, `kill` and service managers send) stops a job as Ctrl-C
    does: a running loop reports what ran and closes its recording. Returns the previous
    handler (None when this is not the main thread, where Python cannot set one)."""
    def stop(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")
    try:
        return signal.signal(signal.SIGTERM, stop)
    except ValueError:  # not the main thread
        return None
