"""What the jobs of the command line share: the scenario and output options, the checks
of option values (argparse types), the output folder check and a progress bar.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from endo_drake.loop_options import ORACLES, PLANTS
from endo_drake.scenario import load_scenario, parse_override

#: where the jobs write by default: --out DEFAULT_OUT/<job>
DEFAULT_OUT = Path("analysis") / "out"
#: the choices of --oracle ("none": the vision stages) and of --plant (from loop_options,
#: which the loop's builders read too; it imports neither Drake nor torch)
ORACLE_CHOICES = ("none", *ORACLES)
PLANT_CHOICES = PLANTS


def add_scenario_args(parser: argparse.ArgumentParser) -> None:
    """--scenario and --set (its overrides): read them with `scenario_from_args`."""
    parser.add_argument("--scenario", default="default",
                        help="scenario name (in endo_drake/scenarios/) or YAML path "
                             "(default: %(default)s)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="override a scenario field, e.g. --set servo.gain_per_s=2 "
                             "(repeatable; the value is read as YAML)")


def add_out(parser: argparse.ArgumentParser, name: str) -> None:
    """--out, a folder (default: DEFAULT_OUT/name), checked by `main` before the job runs."""
    parser.add_argument("--out", default=str(DEFAULT_OUT / name),
                        help="output folder (default: %(default)s)")
    parser.set_defaults(out_is_folder=True)


def add_evaluation_data(parser: argparse.ArgumentParser, data_help: str, tips_default: str
                        ) -> None:
    """--data (repeatable), --tips and --weights of an `evaluate` job."""
    parser.add_argument("--data", required=True, action="append", help=data_help)
    parser.add_argument("--tips", default=None, metavar="FILE",
                        help=f"tips file for the one --data {tips_default}")
    parser.add_argument("--weights", default=None,
                        help="weights file (default: the shipped one)")


def check_output_folder(path: str | Path, flag: str = "--out") -> Path:
    """Make sure a job can write its results to folder `path` before it starts (a run that
    fails only at its end loses them): it must be a folder or creatable as one, and a file
    must be writable in it. Creates it.

    Raises:
        ValueError: says which flag, which path and why.
    """
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{flag} {folder}: exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".endo_drake_write_check_{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"{flag} {folder}: cannot write there ({e.strerror or e})") from None
    return folder


def scenario_from_args(args: argparse.Namespace):
    """The scenario of --scenario with the --set overrides applied."""
    overrides = dict(parse_override(text) for text in args.overrides)
    return load_scenario(args.scenario, overrides=overrides)


def speed_limit(text: str) -> float | str | None:
    """An argparse type: a speed limit > 0 m/s, 'none' (None) or 'scenario' (the text)."""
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


def count(low: int, high: int):
    """An argparse type: an integer in [low, high]."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be in {low}..{high}, got {value}")
        return value
    return parse


def localization_size(text: str) -> int:
    """--size of localize: 0 (the full frame) or 32..4096 px (a larger square does not fit
    in memory; a smaller one has no tool left to skeletonize)."""
    value = count(0, 4096)(text)
    if 0 < value < 32:
        raise argparse.ArgumentTypeError(f"must be 0 (the full frame) or 32..4096, got {value}")
    return value


def positive(text: str) -> float:
    """An argparse type: a finite number > 0 (inf and nan are refused)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {value}")
    return value


class Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, total: int | None, label: str) -> None:
        self.total, self.label, self.done = total, label, 0

    def step(self, note: str = "") -> None:
        self.done += 1
        if self.total:
            width = 30
            filled = int(width * self.done / self.total)
            bar = "#" * filled + "-" * (width - filled)
            text = f"\r{self.label} [{bar}] {self.done}/{self.total} {note}"
        else:
            text = f"\r{self.label} {self.done} {note}"
        print(text[:120].ljust(60), end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        print(file=sys.stderr)
