"""`endo-drake analyze STUDY`: the studies that make the project's figures and tables
(endo_drake.analysis).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from endo_drake.cli.common import (
    add_out,
    add_scenario_args,
    positive,
    scenario_from_args,
    speed_limit,
)


def _cmd_vs_methods(args: argparse.Namespace) -> int:
    from endo_drake.analysis import vs_methods
    vs_methods.main(scenario_from_args(args), Path(args.out), duration=args.duration, dt=args.dt,
                    v_max=args.v_max)
    return 0


def _cmd_ekf(args: argparse.Namespace) -> int:
    from endo_drake.analysis import ekf_accuracy
    ekf_accuracy.main(Path(args.out), seeds=args.seeds, duration_s=args.duration)
    return 0


def _cmd_stereo(args: argparse.Namespace) -> int:
    from endo_drake.analysis import stereo_dvrk
    stereo_dvrk.main(Path(args.out), window=args.window)
    return 0


def _cmd_station(args: argparse.Namespace) -> int:
    from endo_drake.analysis import station_rtf
    station_rtf.main(Path(args.out), Path(args.figures) if args.figures else None)
    return 0


def _cmd_stability(args: argparse.Namespace) -> int:
    from endo_drake.analysis import delay_stiffness
    delay_stiffness.main(scenario_from_args(args), Path(args.out), quick=args.quick,
                         json_path=args.json, figures=args.figures)
    return 0


def _cmd_segmentation_eval(args: argparse.Namespace) -> int:
    from endo_drake.analysis import segmentation_eval
    segmentation_eval.main(Path(args.out), args.synthetic, args.weights, args.figures)
    return 0


def _cmd_localize_eval(args: argparse.Namespace) -> int:
    from endo_drake.analysis import localize_eval
    localize_eval.main(Path(args.out), frames=args.frames,
                       figures_dir=Path(args.figures) if args.figures else None)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `analyze` and its studies."""
    analyze = subparsers.add_parser(
        "analyze", help="run a study that makes figures and tables",
        description="Studies that make the project's figures and tables.")
    studies = analyze.add_subparsers(dest="study", metavar="STUDY", required=True)
    vs = studies.add_parser(
        "vs-methods", help="compare IBVS, IBVS+DC, 3D IBVS, PBVS and hybrid (paper's figure)",
        description="Kinematic simulation of the five visual servoing laws on the oblique "
                    "endoscope, for a small and a large initial depth error. Writes "
                    "vs_methods.png, vs_methods_errors.png, vs_methods.md and vs_methods.json.")
    add_scenario_args(vs)
    add_out(vs, "vs_methods")
    vs.add_argument("--duration", type=positive, default=20.0,
                    help="simulated time per run, s (default: %(default)s)")
    vs.add_argument("--dt", type=positive, default=0.01,
                    help="integration step, s (default: %(default)s)")
    vs.add_argument("--v-max", type=speed_limit, default="scenario",
                    help="tip speed limit, m/s, 'none', or 'scenario' for the scenario's "
                         "servo.tip_speed_limit_m_per_s (default: %(default)s)")
    vs.set_defaults(func=_cmd_vs_methods)
    ekf = studies.add_parser(
        "ekf", help="tip EKF vs raw stereo triangulation: depth RMS, gaps",
        description="Simulated Tipcam at 9 Hz with 0.5 px noise: depth and image RMS of the EKF "
                    "and of raw triangulation for several tip motions, and the error after a "
                    "1 s measurement gap. Writes ekf_accuracy.md, .json and .png.")
    add_out(ekf, "ekf")
    ekf.add_argument("--seeds", type=int, default=4, help="runs per motion (default: 4)")
    ekf.add_argument("--duration", type=positive, default=60.0,
                     help="simulated time per run, s (default: %(default)s)")
    ekf.set_defaults(func=_cmd_ekf)
    st = studies.add_parser(
        "stereo", help="NCC stereo on the real dVRK pairs: disparity and 3D errors",
        description="Match the hand-clicked left tips of ../shared/realdata/dvrk-stereo-tips "
                    "in the right images; disparity error against the clicks and 3D RMS after a "
                    "rigid fit to the robot's tip positions.")
    add_out(st, "stereo")
    st.add_argument("--window", type=int, default=64, help="NCC window, px (default 64)")
    st.set_defaults(func=_cmd_stereo)
    le = studies.add_parser(
        "localize", help="tooltip localization: precision, recall, sides, ms/frame",
        description="The localizer on synthetic masks with known tips and on the real "
                    "CholecSeg8k frames (annotated tips), with the paper's protocol and a "
                    "distance variant. Writes localize.md, .json and overlays.")
    add_out(le, "localize_eval")
    le.add_argument("--frames", type=int, default=300, help="synthetic frames (default 300)")
    le.add_argument("--figures", default=None,
                    help="also write a sheet of real-frame overlays into this folder "
                         "(analysis/figures for the committed one)")
    le.set_defaults(func=_cmd_localize_eval)
    sn = studies.add_parser(
        "station", help="simulated station: real-time factor, RCM at the speed limit, picture",
        description="Real-time factor of the simulated station alone and with both cameras at "
                    "10 and 30 Hz, the RCM deviation at the speed limit, and (with --figures) "
                    "a rendered left image beside its label image.")
    add_out(sn, "station")
    sn.add_argument("--figures", default=None, help="write the picture into this folder")
    sn.set_defaults(func=_cmd_station)
    sb = studies.add_parser(
        "stability", help="delay/stiffness/gain/rate: stability region, step responses",
        description="The analysis variant of the loop linearized with Drake (AutoDiffXd): "
                    "spectral radius and dominant damping over latency, fixture stiffness, "
                    "servo gain and measurement rate; the largest stable gain; step "
                    "responses of the nonlinear variant. --json writes the contract "
                    "{operating_point, max_stable_gain}.")
    add_scenario_args(sb)
    add_out(sb, "stability")
    sb.add_argument("--quick", action="store_true", help="a coarse grid (under a minute)")
    sb.add_argument("--json", default=None, help="also write the JSON here")
    sb.add_argument("--figures", default=None, help="also write the figures here")
    sb.set_defaults(func=_cmd_stability)
    sg = studies.add_parser(
        "segmentation", help="the segmenter on held-out synthetic and real frames, speed",
        description="Tool IoU of a weights file (default: the shipped one) on a held-out "
                    "synthetic set (--synthetic, e.g. `endo-drake dataset --seed 1`) and the "
                    "real CholecSeg8k frames, an overlay sheet of the real frames, and the "
                    "inference time of the compact and paper U-Nets on this CPU.")
    add_out(sg, "segmentation")
    sg.add_argument("--synthetic", default=None, help="held-out image/mask folder")
    sg.add_argument("--weights", default=None, help="weights file (default: the shipped one)")
    sg.add_argument("--figures", default=None, help="also write the overlay sheet here")
    sg.set_defaults(func=_cmd_segmentation_eval)
