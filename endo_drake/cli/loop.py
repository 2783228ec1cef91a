"""The closed loop: `endo-drake simulate` (the simulated trainer), `hardware` (the
hardware station), `sweep` (runs over scenario fields) and `campaign` (runs with
faults injected).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from endo_drake.cli.common import (
    ORACLE_CHOICES,
    PLANT_CHOICES,
    add_out,
    add_scenario_args,
    positive,
    scenario_from_args,
)
from endo_drake.faults import FAULTS
from endo_drake.loop_options import LoopOptions
from endo_drake.servo import METHODS


def _instruction(text: str):
    """'12.5:stop tracking' -> TimedInstruction(12.5, 'stop tracking') (checked phrase)."""
    from endo_drake.supervision import parse_instruction
    from endo_drake.systems.supervisor import TimedInstruction
    when, sep, phrase = text.partition(":")
    try:
        t = float(when)
    except ValueError:
        t = float("nan")
    if not sep or not (t >= 0.0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected TIME:PHRASE, e.g. "
                                         "'12.5:stop tracking'")
    try:
        parse_instruction(phrase)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return TimedInstruction(t, phrase.strip())


def _seed(args: argparse.Namespace) -> int | None:
    """--seed, which sets surgeon.seed for the run: giving it and --set surgeon.seed as well
    is an error (the run would ignore one of them)."""
    if args.seed is not None and any(o.split("=", 1)[0].strip() == "surgeon.seed"
                                     for o in args.overrides):
        raise ValueError(f"the seed is given twice: --seed {args.seed} and --set "
                         f"surgeon.seed=...; give one of them")
    return args.seed


def _cmd_simulate(args: argparse.Namespace) -> int:
    from endo_drake.simulate import simulate, summary
    seed = _seed(args)
    scenario = scenario_from_args(args)
    oracle = None if args.oracle == "none" else args.oracle
    if args.plant == "ideal" and oracle is None:
        raise ValueError("--plant ideal has no cameras: use it with --oracle")
    segment = None
    if args.true_masks:
        if args.weights is not None or oracle is not None:
            raise ValueError("--true-masks replaces the segmenter of the vision loop: not with "
                             "--weights or --oracle")
        from endo_drake.systems.oracle import TrueMasks
        segment = TrueMasks()
    elif args.weights is not None:
        from endo_drake.vision.segmentation import Segmenter
        segment = Segmenter.load(args.weights)
    options = LoopOptions(args.duration, oracle=oracle, method=args.method, plant=args.plant,
                          seed=seed, replay=not args.no_replay, progress=not args.quiet)
    report = simulate(scenario, options, args.out, instructions=args.instruct,
                      segment=segment)
    print(summary(report))
    out = Path(args.out)
    replay = out / "replay.html"
    print(f"open {out / 'index.html'} in a browser (the run's page: its view, plots and "
          f"replay); report: {out / 'report.json'}"
          + (f"; replay: {replay}" if replay.is_file() else ""))
    return 0


def _add_loop_args(parser: argparse.ArgumentParser, oracle_help: str) -> None:
    """--seed, --method, --oracle, --no-replay and --quiet of the closed-loop jobs."""
    parser.add_argument("--seed", type=int, default=None,
                        help="surgeon plan and oracle noise: sets surgeon.seed (default: the "
                             "scenario's, 0)")
    parser.add_argument("--method", choices=METHODS, default=None,
                        help="servo law (default: the scenario's)")
    parser.add_argument("--oracle", nargs="?", const="oracle-2d", choices=ORACLE_CHOICES,
                        default="none", help=oracle_help)
    parser.add_argument("--no-replay", action="store_true", help="skip the Meshcat replay")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _link_line(link: dict) -> str:
    lat = link["status_latency"]
    line = (f"robot link: {link['state']} ({link['reason']}); status {link['status_accepted']} "
            f"accepted, rejected {link['status_rejected'] or 'none'}; clamped "
            f"{link['commands_clamped'] or 'none'}")
    if lat["n"]:
        line += f"; status latency median {lat['median_ms']:.1f} ms, p99 {lat['p99_ms']:.1f} ms"
    if "command_latency" in link and link["command_latency"]["n"]:
        c = link["command_latency"]
        line += f"; command latency median {c['median_ms']:.1f} ms, p99 {c['p99_ms']:.1f} ms"
    return line


def _cmd_hardware(args: argparse.Namespace) -> int:
    from endo_drake.simulate import replay_session, simulate, summary
    scenario = scenario_from_args(args)
    if args.replay:
        report = replay_session(scenario, args.replay, method=args.method,
                                duration=args.duration, out_dir=args.out,
                                progress=not args.quiet)
        print(f"replayed {report['session']} for {report['duration_s']:.1f} s through the "
              f"hardware station and the {report['method']} controller: "
              f"{report['commands_compared']} commands compared, reference velocity "
              f"difference RMS {report['velocity_difference_rms_m_s'] or 0.0:.2e} m/s (max "
              f"{report['velocity_difference_max_m_s'] or 0.0:.2e}; recorded speed RMS "
              f"{report['recorded_speed_rms_m_s'] or 0.0:.2e} m/s)")
        print(_link_line(report["link"]))
        print(f"report: {Path(args.out) / 'replay_report.json'}")
        return 0
    if not args.sim_driver and scenario.hardware.lcm_url.startswith("memq://"):
        raise ValueError("hardware.lcm_url is memq://, which reaches only this process: no "
                         "robot driver can answer. Use --sim-driver, or --set "
                         "hardware.lcm_url=udpm://239.255.76.67:7667?ttl=0 with the driver "
                         "running on this machine")
    oracle = None if args.oracle == "none" else args.oracle
    if oracle is not None and not args.sim_driver:
        raise ValueError("--oracle needs --sim-driver (its ground truth feeds the oracle)")
    duration = args.duration if args.duration is not None else 60.0
    seed = _seed(args)
    options = LoopOptions(duration, oracle=oracle, method=args.method, seed=seed,
                          hardware=True, sim_driver=args.sim_driver, record=args.record,
                          replay=args.sim_driver and not args.no_replay,
                          progress=not args.quiet)
    report = simulate(scenario, options, args.out)
    print(summary(report))
    print(_link_line(report["link"]))
    if args.record:
        print(f"session recorded in {args.record} (replay: endo-drake hardware --replay "
              f"{args.record})")
    print(f"report: {Path(args.out) / 'report.json'}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from endo_drake import sweep
    seeds = [int(v) for v in (args.seeds or "0").split(",") if v.strip()]
    points: list[dict] = []
    if args.param:
        grid = {}
        for text in args.param:
            key, sep, values = text.partition("=")
            if not sep or not values:
                raise ValueError(f"--param {text!r}: expected KEY=V1,V2,...")
            try:
                grid[key.strip()] = sweep.parse_values(values)
            except ValueError as e:
                raise ValueError(f"--param {key.strip()}: {e}") from None
        points += sweep.grid_points(grid, seeds)
    if args.range:
        if not args.random:
            raise ValueError("--range needs --random N (how many samples)")
        ranges = {}
        for text in args.range:
            key, sep, bounds = text.partition("=")
            lo, colon, hi = bounds.partition(":")
            if not (sep and colon):
                raise ValueError(f"--range {text!r}: expected KEY=LOW:HIGH")
            ranges[key.strip()] = (float(lo), float(hi))
        points += sweep.random_points(ranges, args.random, seed=seeds[0] if seeds else 0)
    if not points and args.seeds is not None and not args.random:
        points = sweep.grid_points({}, seeds)  # the scenario as it is, on each seed
    if not points:
        raise ValueError("nothing to sweep: give --param KEY=V1,V2, --random N --range "
                         "KEY=LOW:HIGH, or --seeds S1,S2 alone (the scenario as it is)")
    from endo_drake.scenario import load_scenario
    for p in points[:1]:  # a bad key or value fails here, once, with the field's name
        load_scenario(args.scenario, overrides=p["overrides"])
    oracle = None if args.oracle == "none" else args.oracle
    rows = sweep.run_sweep(points, args.out, duration=args.duration, oracle=oracle,
                           plant=args.plant, method=args.method, scenario=args.scenario,
                           workers=args.workers, scheduler=args.scheduler,
                           resume=not args.no_resume, weights=args.weights,
                           true_masks=args.true_masks)
    plot = sweep.summary_plots(rows, args.out)
    bad = sum(1 for r in rows if r.get("error"))
    print(f"{len(rows)} points ({bad} failed): {Path(args.out) / 'results.csv'}"
          + (f", {plot}" if plot else ""))
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    from endo_drake import campaign
    faults = [n.strip() for n in args.faults.split(",") if n.strip()] if args.faults else None
    oracle = None if args.oracle == "none" else args.oracle
    result = campaign.run_campaign(args.runs, args.out, duration=args.duration, faults=faults,
                                   plant=args.plant, oracle=oracle, seed=args.seed,
                                   workers=args.workers, scheduler=args.scheduler,
                                   scenario=args.scenario, hardware=args.hardware)
    plot = campaign.campaign_plot(result, args.out)
    print(campaign.summary_text(result))
    print(f"campaign: {Path(args.out) / 'campaign.json'}, {plot}")
    return 1 if result["crashed"] or result["safety_violations"] else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `simulate`, `hardware`, `sweep` and `campaign`."""
    sim = subparsers.add_parser(
        "simulate", help="the closed loop in the simulated trainer: report, plots, replay",
        description="The simulated surgeon does the LASTT exercise while the endoscope tracks "
                    "the scenario's target (right hand) with the full vision loop (or an "
                    "oracle). Writes index.html (the run's page: the endoscope's view with the "
                    "loop's overlay, view.webm; the plots; the replay), report.json, "
                    "summary.txt, measurements.csv, the plots and replay.html (Meshcat) to "
                    "--out. Ctrl-C stops early and still writes the report.")
    add_scenario_args(sim)
    add_out(sim, "simulate")
    sim.add_argument("--duration", type=positive, default=60.0,
                     help="simulated time, s (default: %(default)s)")
    _add_loop_args(sim, "replace the vision stages by the simulator's truth (--oracle alone: "
                        "oracle-2d, noisy projected tips; oracle-3d: exact s^c)")
    sim.add_argument("--instruct", type=_instruction, action="append", default=[],
                     metavar="TIME:PHRASE", help="an instruction at a time, e.g. "
                     "'20:zoom in' (repeatable)")
    sim.add_argument("--plant", choices=PLANT_CHOICES, default="arm",
                     help="arm: the Virtuose arm in MultibodyPlant; ideal: the ideal RCM plant "
                          "(oracle only, no replay, fast)")
    sim.add_argument("--weights", default=None, metavar="FILE",
                     help="the segmenter's weights (default: the shipped models/unet_compact.pt"
                          "; e.g. a candidate of models/README.md)")
    sim.add_argument("--true-masks", action="store_true",
                     help="the renderer's own tool masks instead of the segmenter's (the rest "
                          "of the vision loop unchanged): what the segmenter costs")
    sim.set_defaults(func=_cmd_simulate)

    hw = subparsers.add_parser(
        "hardware", help="the closed loop through the hardware station (LCM + camera)",
        description="The unchanged controller on the hardware station: the robot's status "
                    "and commands over LCM (scenario.hardware; stations.link documents the "
                    "messages), the camera over LCM or from the framegrabber. --sim-driver "
                    "runs the simulated robot driver on the same link in this process; "
                    "without it the loop runs in real time against the robot's driver; "
                    "--replay reruns a recorded session through the controller offline.")
    add_scenario_args(hw)
    add_out(hw, "hardware")
    mode = hw.add_mutually_exclusive_group()
    mode.add_argument("--sim-driver", action="store_true",
                      help="run the simulated robot driver (the simulation station speaking "
                           "only LCM) on the same link")
    mode.add_argument("--replay", default=None, metavar="SESSION",
                      help="rerun a recorded session (a folder written by --record)")
    hw.add_argument("--record", default=None, metavar="DIR",
                    help="record the session (LCM log of the robot channels + the video)")
    hw.add_argument("--duration", type=positive, default=None,
                    help="s (default: 60, or the whole recorded session with --replay)")
    _add_loop_args(hw, "with --sim-driver: the simulated driver's truth instead of the vision "
                       "stages (tests the link fast)")
    hw.set_defaults(func=_cmd_hardware)

    sw = subparsers.add_parser(
        "sweep", help="closed-loop runs over scenario fields (grid or random), local or Dask",
        description="Each point is a closed-loop run (oracle-2d on the ideal plant by "
                    "default) with its report metrics, in --out/results.csv (resumable) and "
                    "sweep.png. Runs on a local process pool, or on a Dask cluster with "
                    "--scheduler tcp://HOST:PORT.")
    sw.add_argument("--scenario", default="default", help="scenario name or YAML path")
    sw.add_argument("--param", action="append", default=[], metavar="KEY=V1,V2,...",
                    help="a grid axis (repeatable)")
    sw.add_argument("--random", type=int, default=0, metavar="N",
                    help="N random samples of the --range fields")
    sw.add_argument("--range", action="append", default=[], metavar="KEY=LOW:HIGH")
    sw.add_argument("--seeds", default=None,
                    help="seeds of each grid point (default 0); alone, the scenario as it "
                         "is on each seed")
    sw.add_argument("--duration", type=positive, default=30.0, help="s per run")
    sw.add_argument("--oracle", choices=ORACLE_CHOICES, default="oracle-2d")
    sw.add_argument("--plant", choices=PLANT_CHOICES, default="ideal")
    sw.add_argument("--method", choices=METHODS, default=None)
    sw.add_argument("--workers", type=int, default=2, help="local processes (default 2)")
    sw.add_argument("--scheduler", default=None, help="a Dask scheduler, tcp://HOST:PORT")
    sw.add_argument("--no-resume", action="store_true", help="ignore an existing table")
    sw.add_argument("--weights", default=None, metavar="FILE",
                    help="the full-vision loop's segmenter weights (default: the shipped file)")
    sw.add_argument("--true-masks", action="store_true",
                    help="the full-vision loop with the renderer's own tool masks instead of "
                         "the segmenter's")
    add_out(sw, "sweep")
    sw.set_defaults(func=_cmd_sweep)

    cp = subparsers.add_parser(
        "campaign", help="randomized closed-loop runs with faults injected, local or Dask",
        description="Each run draws a surgeon, a start pose and faults at random times from "
                    "the library (" + ", ".join(FAULTS) + "), and is scored for crashes, "
                    "safety (tip speed within 2 %, RCM, workspace, NaN), motion on invalid "
                    "data and each fault's recovery: --out/campaign.json, campaign.png. "
                    "Exit code 1 when a run crashed or broke a safety bound.")
    cp.add_argument("--runs", type=int, required=True, help="number of runs")
    cp.add_argument("--duration", type=positive, default=20.0, help="s per run (>= 5)")
    cp.add_argument("--faults", default=None, metavar="NAME,...",
                    help="the faults to draw from (default: all that the loop can take)")
    cp.add_argument("--plant", choices=PLANT_CHOICES, default="arm")
    cp.add_argument("--oracle", choices=ORACLE_CHOICES, default="oracle-2d",
                    help="none: full vision (the image faults)")
    cp.add_argument("--seed", type=int, default=0, help="the campaign's seed")
    cp.add_argument("--hardware", action="store_true",
                    help="through the hardware station and the simulated driver on LCM "
                         "(memq): the link faults")
    cp.add_argument("--scenario", default="default", help="scenario name or YAML path")
    cp.add_argument("--workers", type=int, default=2, help="local processes (default 2)")
    cp.add_argument("--scheduler", default=None, help="a Dask scheduler, tcp://HOST:PORT")
    add_out(cp, "campaign")
    cp.set_defaults(func=_cmd_campaign)
