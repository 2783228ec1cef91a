"""`endo-drake scenario show|list`: inspect the scenario files."""

from __future__ import annotations

import argparse

from endo_drake.cli.common import add_scenario_args, scenario_from_args
from endo_drake.scenario import available_scenarios, scenario_to_yaml


def _cmd_scenario_show(args: argparse.Namespace) -> int:
    print(scenario_to_yaml(scenario_from_args(args)), end="")
    return 0


def _cmd_scenario_list(args: argparse.Namespace) -> int:
    print("\n".join(available_scenarios()))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `scenario` and its actions."""
    scenario = subparsers.add_parser("scenario", help="list or show scenarios",
                                     description="Inspect scenario files.")
    scen_sub = scenario.add_subparsers(dest="action", metavar="ACTION", required=True)
    show = scen_sub.add_parser("show", help="print a scenario, defaults and overrides applied",
                               description="Load, validate and print a scenario as YAML.")
    add_scenario_args(show)
    show.set_defaults(func=_cmd_scenario_show)
    lst = scen_sub.add_parser("list", help="names of the shipped scenarios",
                              description="List the scenario files in endo_drake/scenarios/.")
    lst.set_defaults(func=_cmd_scenario_list)
