"""The `endo-drake` command line: one subcommand per job."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from endo_drake import __version__
from endo_drake.scenario import (
    ScenarioError,
    available_scenarios,
    load_scenario,
    parse_override,
    scenario_to_yaml,
)

DEFAULT_OUT = Path("analysis") / "out"


def _add_scenario_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="default",
                        help="scenario name (in endo_drake/scenarios/) or YAML path "
                             "(default: %(default)s)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="override a scenario field, e.g. --set servo.gain_per_s=2 "
                             "(repeatable; the value is read as YAML)")


def _scenario(args: argparse.Namespace):
    overrides = dict(parse_override(text) for text in args.overrides)
    return load_scenario(args.scenario, overrides=overrides)


def _speed_limit(text: str) -> float | str | None:
    if text == "scenario":
        return text
    if text.lower() == "none":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected m/s, 'none' or 'scenario', got {text!r}") from None
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"speed limit must be > 0 m/s, got {value}")
    return value


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def _cmd_vs_methods(args: argparse.Namespace) -> int:
    from endo_drake.analysis import vs_methods
    vs_methods.main(_scenario(args), Path(args.out), duration=args.duration, dt=args.dt,
                    v_max=args.v_max)
    return 0


def _cmd_ekf(args: argparse.Namespace) -> int:
    from endo_drake.analysis import ekf_accuracy
    ekf_accuracy.main(Path(args.out), seeds=args.seeds, duration_s=args.duration)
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


def _cmd_scenario_show(args: argparse.Namespace) -> int:
    print(scenario_to_yaml(_scenario(args)), end="")
    return 0


def _cmd_scenario_list(args: argparse.Namespace) -> int:
    print("\n".join(available_scenarios()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `endo-drake`."""
    parser = argparse.ArgumentParser(
        prog="endo-drake",
        description="Autonomous robotic endoscope control (Drake). Each subcommand has --help.")
    parser.add_argument("--version", action="version", version=f"endo-drake {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    analyze = sub.add_parser("analyze", help="run a study that makes figures and tables",
                             description="Studies that make the project's figures and tables.")
    studies = analyze.add_subparsers(dest="study", metavar="STUDY", required=True)
    vs = studies.add_parser(
        "vs-methods", help="compare IBVS, IBVS+DC, 3D IBVS, PBVS and hybrid (paper's figure)",
        description="Kinematic simulation of the five visual servoing laws on the oblique "
                    "endoscope, for a small and a large initial depth error. Writes "
                    "vs_methods.png, vs_methods_errors.png, vs_methods.md and vs_methods.json.")
    _add_scenario_args(vs)
    vs.add_argument("--out", default=str(DEFAULT_OUT / "vs_methods"),
                    help="output folder (default: %(default)s)")
    vs.add_argument("--duration", type=_positive, default=20.0,
                    help="simulated time per run, s (default: %(default)s)")
    vs.add_argument("--dt", type=_positive, default=0.01,
                    help="integration step, s (default: %(default)s)")
    vs.add_argument("--v-max", type=_speed_limit, default="scenario",
                    help="tip speed limit, m/s, 'none', or 'scenario' for the scenario's "
                         "servo.tip_speed_limit_m_per_s (default: %(default)s)")
    vs.set_defaults(func=_cmd_vs_methods)
    ekf = studies.add_parser(
        "ekf", help="tip EKF vs raw stereo triangulation: depth RMS, gaps",
        description="Simulated Tipcam at 9 Hz with 0.5 px noise: depth and image RMS of the EKF "
                    "and of raw triangulation for several tip motions, and the error after a "
                    "1 s measurement gap. Writes ekf_accuracy.md, .json and .png.")
    ekf.add_argument("--out", default=str(DEFAULT_OUT / "ekf"),
                     help="output folder (default: %(default)s)")
    ekf.add_argument("--seeds", type=int, default=4, help="runs per motion (default: 4)")
    ekf.add_argument("--duration", type=_positive, default=60.0,
                     help="simulated time per run, s (default: %(default)s)")
    ekf.set_defaults(func=_cmd_ekf)

    instruct = sub.add_parser(
        "instruct", help="parse an AIT instruction phrase (e.g. \"zoom to 6 cm\")",
        description="Show the typed instruction a phrase becomes, or list the accepted phrases.")
    instruct.add_argument("phrase", nargs="*", help="the words of the instruction")
    instruct.add_argument("--list", action="store_true", help="list the accepted phrases")
    instruct.set_defaults(func=_cmd_instruct)

    scenario = sub.add_parser("scenario", help="list or show scenarios",
                              description="Inspect scenario files.")
    scen_sub = scenario.add_subparsers(dest="action", metavar="ACTION", required=True)
    show = scen_sub.add_parser("show", help="print a scenario, defaults and overrides applied",
                               description="Load, validate and print a scenario as YAML.")
    _add_scenario_args(show)
    show.set_defaults(func=_cmd_scenario_show)
    lst = scen_sub.add_parser("list", help="names of the shipped scenarios",
                              description="List the scenario files in endo_drake/scenarios/.")
    lst.set_defaults(func=_cmd_scenario_list)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `endo-drake` console script."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as e:
        print(f"endo-drake: scenario error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
