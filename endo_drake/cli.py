"""The `endo-drake` command line: one subcommand per job."""

from __future__ import annotations

import argparse
import os
import signal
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


def _add_out(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--out", default=str(DEFAULT_OUT / name),
                        help="output folder (default: %(default)s)")
    parser.set_defaults(out_is_folder=True)


def _add_evaluation_data(parser: argparse.ArgumentParser, data_help: str, tips_default: str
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


def _count(low: int, high: int):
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


def _localization_size(text: str) -> int:
    """--size of localize: 0 (the full frame) or 32..4096 px (a larger square does not fit
    in memory; a smaller one has no tool left to skeletonize)."""
    value = _count(0, 4096)(text)
    if 0 < value < 32:
        raise argparse.ArgumentTypeError(f"must be 0 (the full frame) or 32..4096, got {value}")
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
    delay_stiffness.main(_scenario(args), Path(args.out), quick=args.quick,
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


class _Progress:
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


def _cmd_localize(args: argparse.Namespace) -> int:
    import json

    import cv2

    from endo_drake.vision.frames import count_frames, read_frames
    from endo_drake.vision.pipeline import localize_frame
    from endo_drake.vision.preprocess import StereoCalibration

    segmenter = None
    if args.mask is None:  # the masks come from the segmenter
        from endo_drake.vision.segmentation import Segmenter, WeightsError
        try:
            segmenter = Segmenter.load(args.weights)
        except WeightsError as e:
            print(f"endo-drake localize: {e}", file=sys.stderr)
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    calib = StereoCalibration.load(args.calibration) if args.calibration else None
    intrinsics = (calib.fx, calib.fy, calib.cx, calib.cy, calib.baseline) if calib else None
    masks = read_frames(args.mask, cv2.IMREAD_GRAYSCALE) if args.mask else None
    rights = read_frames(args.stereo) if args.stereo else None
    progress = _Progress(count_frames(args.input), "localize")
    frames = []
    for index, (name, image) in enumerate(read_frames(args.input)):
        try:
            _, mask = next(masks) if masks is not None else ("", None)
        except StopIteration:
            progress.close()
            print(f"endo-drake localize: {args.mask} has fewer frames than {args.input} "
                  f"(ran out at frame {index}, {name})", file=sys.stderr)
            return 2
        right = None
        if rights is not None:
            try:
                _, right = next(rights)
            except StopIteration:
                progress.close()
                print(f"endo-drake localize: {args.stereo} has fewer frames than "
                      f"{args.input} (ran out at frame {index}, {name})", file=sys.stderr)
                return 2
            if calib is not None:
                image, right = calib.rectify(image, right)
        if segmenter is not None:
            mask = segmenter.predict(image)
        result = localize_frame(image, mask, size=args.size or None, right=right,
                                intrinsics=intrinsics, max_instruments=args.max_instruments,
                                max_tips=args.max_tips)
        frames.append({"index": index, "frame": name, **result.to_json()})
        if args.overlays and index % args.overlay_every == 0:
            cv2.imwrite(str(out / f"{Path(name).stem}_overlay.png"), result.overlay(image))
        progress.step(name)
    progress.close()
    path = out / "tips.json"
    path.write_text(json.dumps({"input": args.input, "mask": args.mask, "stereo": args.stereo,
                                "frames": frames}, indent=1) + "\n")
    with_tips = sum(1 for f in frames if any(i["tips"] for i in f["instruments"]))
    print(f"{len(frames)} frames, {with_tips} with tips; tips: {path}"
          + (f"; overlays: {out}" if args.overlays else ""))
    return 0


def _cmd_track(args: argparse.Namespace) -> int:
    from endo_drake.vision import track
    from endo_drake.vision.frame_to_measurement import StereoIntrinsics
    from endo_drake.vision.frames import FrameSourceError
    from endo_drake.vision.preprocess import CalibrationError, StereoCalibration
    from endo_drake.vision.segmentation import Segmenter, WeightsError

    def fail(message: str) -> int:
        print(f"endo-drake track: {message}", file=sys.stderr)
        return 2

    if args.rectified and args.calibration:
        return fail("give --rectified or --calibration, not both")
    try:
        source = track.open_frames(args.left, args.right, args.interleaved)
        calib = StereoCalibration.load(args.calibration) if args.calibration else None
        intrinsics = track.parse_rectified(args.rectified) if args.rectified else None
        if calib is not None:
            intrinsics = StereoIntrinsics(calib.fx, calib.fy, calib.cx, calib.cy,
                                          calib.baseline)
        rectifier = None
        first = track.first_frame(source)
        if args.interleaved:
            rectifier = track.interleaved_rectifier(first.shape, calib)
        elif calib is not None and tuple(calib.image_size) != (first.shape[1], first.shape[0]):
            raise track.TrackError(f"{args.calibration}: the calibration is for "
                                   f"{calib.image_size[0]}x{calib.image_size[1]} frames, "
                                   f"{args.left} has {first.shape[1]}x{first.shape[0]}")
        fps = args.fps or source.fps or 25.0
        segmenter = Segmenter.load(args.weights)
        tracker = track.Tracker(segmenter, intrinsics, rectifier,
                                None if args.interleaved else calib, fps)
    except (track.TrackError, FrameSourceError, CalibrationError, WeightsError) as e:
        return fail(str(e))
    progress = _Progress(None if source.count is None else -(-source.count // args.every),
                         "track")

    def step(done, total, record):
        found = sum(len(i["tips"]) for i in record.instruments)
        progress.step(f"{record.source}: {record.status}, {found} tips")

    inputs = {"left": args.left, "right": args.right, "interleaved": args.interleaved,
              "weights": args.weights or "models/unet_compact.pt",
              "rectified": args.rectified, "calibration": args.calibration}
    try:
        summary = track.run_track(source, tracker, args.out, overlay=args.overlay,
                                  every=args.every, progress=step, inputs=inputs)
    except (track.TrackError, FrameSourceError) as e:
        progress.close()
        return fail(str(e))
    progress.close()
    out = Path(args.out)
    print((out / "summary.txt").read_text(), end="")
    print(f"tips: {out / 'tips.json'}" + (f"; overlay: {summary['overlay']}"
                                          if summary["overlay"] else ""))
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from endo_drake.vision.frames import read_frames
    from endo_drake.vision.preprocess import calibrate_stereo, split_interleaved

    try:
        cols, rows = (int(v) for v in args.pattern.lower().split("x"))
    except ValueError:
        print(f"endo-drake calibrate: --pattern must be COLSxROWS of inner corners, got "
              f"{args.pattern!r}", file=sys.stderr)
        return 2
    if args.interleaved:
        pairs = [split_interleaved(f, height=args.height) for _, f in
                 read_frames(args.interleaved)]
        lefts, rights = [p[0] for p in pairs], [p[1] for p in pairs]
    elif args.left and args.right:
        lefts = [f for _, f in read_frames(args.left)]
        rights = [f for _, f in read_frames(args.right)]
    else:
        print("endo-drake calibrate: give --left and --right, or --interleaved",
              file=sys.stderr)
        return 2
    progress = _Progress(len(lefts), "chessboards")
    found = []

    def step(i, ok):
        found.append(ok)
        progress.step("found" if ok else "not found")

    calib = calibrate_stereo(lefts, rights, (cols, rows), args.square_mm / 1000.0, step)
    progress.close()
    calib.save(args.out)
    print(f"{sum(found)}/{len(found)} pairs used, RMS {calib.rms_px:.3f} px; rectified fx "
          f"{calib.fx:.1f} px, baseline {1000 * calib.baseline:.3f} mm; written to {args.out}")
    return 0


def _cmd_dataset(args: argparse.Namespace) -> int:
    from endo_drake.stations.dataset import generate
    share = {k: v for k, v in (("raw_share", args.raw_share), ("task_share", args.task_share),
                               ("steel_share", args.steel_share),
                               ("near_share", args.near_share),
                               ("defocus_share", args.defocus_share)) if v is not None}
    m = generate(args.out, args.frames, seed=args.seed, workers=args.workers, **share)
    print(f"{m['frames']} frames ({m['with_tools']} with tools, {m['without_tools']} without) "
          f"in {args.out}")
    return 0


def _frames_record(pairs) -> list[dict]:
    """Which frames of which sets: [{"source", "path", "frames": [names]}] (a checkpoint's
    record of its data)."""
    out: dict[str, dict] = {}
    for p in pairs:
        where = str(p.image if p.frame is not None else p.image.parent.parent)
        out.setdefault(p.source, {"source": p.source, "path": where, "frames": []})
        out[p.source]["frames"].append(p.name)
    return list(out.values())


def _bins(text: str) -> tuple[int, ...]:
    """--context's value: 'none' or comma-separated cells per side (>= 1)."""
    if text.strip().lower() == "none":
        return ()
    try:
        bins = tuple(int(b) for b in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'none' or integers like 1,2,4, got "
                                         f"{text!r}") from None
    if not bins or min(bins) < 1:
        raise argparse.ArgumentTypeError(f"cells per side must be >= 1, got {text!r}")
    return bins


def _cmd_train(args: argparse.Namespace) -> int:
    import dataclasses

    from endo_drake.vision.datasets import find_sets, load_set, split_sources
    from endo_drake.vision.train import TrainConfig, train
    from endo_drake.vision.unet import CONFIGS
    # each option left out keeps the --init file's value, or without one the config's
    base = CONFIGS[args.config]
    if args.init is not None:
        from endo_drake.vision.segmentation import Segmenter
        base = Segmenter.load(args.init).model.config
    model_config = dataclasses.replace(
        base, levels=args.levels or base.levels,
        base_channels=args.channels or base.base_channels,
        context_bins=base.context_bins if args.context is None else args.context,
        bottleneck_blocks=(base.bottleneck_blocks if args.bottleneck_blocks is None
                           else args.bottleneck_blocks),
        block=args.block or base.block)
    pairs, held = split_sources(find_sets(args.data), args.hold_out or [])
    if not pairs:
        raise ValueError("--hold-out leaves no frames to train on")
    val_pairs = find_sets(args.val) if args.val else []
    val_pairs += held
    size = model_config.input_size
    X, Y = load_set(pairs, size, coverage=args.soft_masks, progress=True)
    val = load_set(val_pairs, size, progress=True) if val_pairs else (None, None)
    record = {"trained_on": _frames_record(pairs),
              "validated_on": _frames_record(val_pairs),
              "init": None if args.init is None else str(args.init)}
    sets = ", ".join(f"{r['source']} ({len(r['frames'])})" for r in record["trained_on"])
    print(f"training {args.config} on {len(X)} frames: {sets}"
          + (f"; validating on {len(val_pairs)}: " + ", ".join(
              f"{r['source']} ({len(r['frames'])})" for r in record["validated_on"])
             if val_pairs else ""), file=sys.stderr)
    log = train(X, Y, args.out, model_config,
                TrainConfig(epochs=args.epochs, lr=args.lr, halve_every=args.halve_every,
                            batch=args.batch, device=args.device, seed=args.seed,
                            optimizer=args.optimizer, augment=args.augment,
                            ema_decay=args.ema, soft_masks=args.soft_masks,
                            ce_weight=args.ce_weight, revive=args.revive),
                val_images=val[0], val_masks=val[1], resume=args.resume,
                init_weights=args.init, record=record)
    last = log[-1]
    print(f"epoch {last['epoch']}: loss {last['loss']:.4f}"
          + (f", validation IoU {last['val_iou']:.3f}" if "val_iou" in last else "")
          + f"; weights: {Path(args.out) / 'best.pt'}")
    return 0


def _cmd_evaluate_segmentation(args: argparse.Namespace) -> int:
    import contextlib
    import json

    from endo_drake.analysis.segmentation_eval import evaluate_folder, format_table
    from endo_drake.vision.datasets import find_sets
    from endo_drake.vision.segmentation import Segmenter
    if args.tips and len(args.data) != 1:
        raise ValueError("--tips goes with one --data (each set of several has its own "
                         "tips.json)")
    from endo_drake.vision.unet import ReluActivity
    seg = Segmenter.load(args.weights)
    pairs = find_sets(args.data)
    results = {}
    # --dead-channels: the ReLUs of the network the segmenter runs, watched while it
    # segments the frames
    activity = ReluActivity(seg.network) if args.dead_channels else contextlib.nullcontext()
    with activity:
        for source in dict.fromkeys(p.source for p in pairs):
            results[source] = evaluate_folder(
                seg, [p for p in pairs if p.source == source],
                tips=False if args.no_tips else (args.tips or True), progress=True)
    summary = ({"weights": str(args.weights or "shipped"), "sets": results}
               if len(results) > 1 else {"weights": str(args.weights or "shipped"),
                                         **next(iter(results.values()))})
    if args.dead_channels:
        import torch
        dead = activity.dead()
        summary["dead_relu_channels"] = dead
        # every ReLU module of the U-Net is paired with a BatchNorm of its channels
        total = sum(m.num_features for m in seg.model.modules()
                    if isinstance(m, torch.nn.BatchNorm2d))
        print(f"ReLU channels that never fire on these {len(pairs)} frames: "
              f"{sum(map(len, dead.values()))}"
              + f" of {total}" + "".join(f"; {k}: {v}" for k, v in dead.items()))
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")
    print(format_table(results))
    for name, r in results.items():
        if r["mean_iou"] is not None:
            print(f"{name}: {r['frames']} frames: mean tool IoU {r['mean_iou']:.3f}, pooled "
                  f"{r['pooled_iou']:.3f}")
    return 0


def _cmd_evaluate_track(args: argparse.Namespace) -> int:
    import json

    from endo_drake.analysis import track_eval
    if args.tips and len(args.data) != 1:
        raise ValueError("--tips goes with one --data (each video has its own tips.json)")
    out = check_output_folder(args.out)
    rows = {}
    for data in args.data:
        path = Path(data)
        name = path.name if path.is_dir() else f"{path.parent.name}_{path.stem}"
        folder = out / name if len(args.data) > 1 else out
        if (path / "annotations.json").is_file():
            r = track_eval.evaluate_dvrk(path, args.weights, folder, overlay=args.overlay)
            print(f"{path}: {r['correct']}/{r['pairs']} left tips within "
                  f"{r['correct_within_px']:.1f} px (median error {r['median_error_px']:.1f} "
                  f"px); 3D RMS after a rigid fit to the robot: "
                  + (f"{r['rms_mm']:.2f} mm over {r['correct_with_3d']} tips"
                     if r["rms_mm"] is not None else "too few tips")
                  + f" (hand clicks: {r['hand_clicks_rms_mm']:.2f} mm)")
        else:
            video = path / "video.avi" if path.is_dir() else path
            r = track_eval.evaluate_video(video, args.weights, folder, tips=args.tips,
                                          overlay=args.overlay)
            t = r["tips"]
            print(f"{video}: {r['frames']} frames: tips precision {t['precision']:.3f}, "
                  f"recall {t['recall']:.3f}, frames with a correct tip "
                  f"{t['frames_with_a_correct_tip']:.3f}, sides {t['side_accuracy']:.3f} "
                  f"(within {t['tolerance_px']:.0f} px); {r['timings_ms']['total']['median']}"
                  f" ms a frame (median)")
        rows[str(path)] = r
    if args.json:
        Path(args.json).write_text(json.dumps({"weights": str(args.weights or "shipped"),
                                               "sets": rows}, indent=1) + "\n")
    return 0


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


def _cmd_simulate(args: argparse.Namespace) -> int:
    from endo_drake.simulate import simulate, summary
    scenario = _scenario(args)
    oracle = None if args.oracle == "none" else args.oracle
    if args.plant == "ideal" and oracle is None:
        raise ValueError("--plant ideal has no cameras: use it with --oracle")
    segment = None
    if args.weights is not None:
        from endo_drake.vision.segmentation import Segmenter
        segment = Segmenter.load(args.weights)
    report = simulate(scenario, args.duration, args.out, seed=args.seed, oracle=oracle,
                      method=args.method, instructions=args.instruct,
                      progress=not args.quiet, replay=not args.no_replay, plant=args.plant,
                      segment=segment)
    print(summary(report))
    out = Path(args.out)
    replay = out / "replay.html"
    print(f"report: {out / 'report.json'}; plots: {out}/*.png"
          + (f"; replay: open {replay} in a browser" if replay.is_file() else ""))
    return 0


def _add_loop_args(parser: argparse.ArgumentParser, oracle_help: str) -> None:
    """--seed, --method, --oracle, --no-replay and --quiet of the closed-loop jobs."""
    parser.add_argument("--seed", type=int, default=0, help="surgeon plan and oracle noise")
    parser.add_argument("--method", choices=["ibvs", "ibvs_dc", "ibvs_3d", "pbvs", "hybrid"],
                        default=None, help="servo law (default: the scenario's)")
    parser.add_argument("--oracle", nargs="?", const="oracle-2d",
                        choices=["none", "oracle-2d", "oracle-3d"], default="none",
                        help=oracle_help)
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
    scenario = _scenario(args)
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
    report = simulate(scenario, duration, args.out, seed=args.seed, method=args.method,
                      oracle=oracle,
                      progress=not args.quiet, replay=args.sim_driver and not args.no_replay,
                      hardware=True, sim_driver=args.sim_driver, record=args.record)
    print(summary(report))
    print(_link_line(report["link"]))
    if args.record:
        print(f"session recorded in {args.record} (replay: endo-drake hardware --replay "
              f"{args.record})")
    print(f"report: {Path(args.out) / 'report.json'}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from endo_drake import sweep
    seeds = [int(v) for v in args.seeds.split(",") if v.strip()]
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
    if not points:
        raise ValueError("nothing to sweep: give --param KEY=V1,V2 and/or --random N "
                         "--range KEY=LOW:HIGH")
    from endo_drake.scenario import load_scenario
    for p in points[:1]:  # a bad key or value fails here, once, with the field's name
        load_scenario(args.scenario, overrides=p["overrides"])
    oracle = None if args.oracle == "none" else args.oracle
    rows = sweep.run_sweep(points, args.out, duration=args.duration, oracle=oracle,
                           plant=args.plant, method=args.method, scenario=args.scenario,
                           workers=args.workers, scheduler=args.scheduler,
                           resume=not args.no_resume, weights=args.weights)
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
    _add_out(vs, "vs_methods")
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
    _add_out(ekf, "ekf")
    ekf.add_argument("--seeds", type=int, default=4, help="runs per motion (default: 4)")
    ekf.add_argument("--duration", type=_positive, default=60.0,
                     help="simulated time per run, s (default: %(default)s)")
    ekf.set_defaults(func=_cmd_ekf)
    st = studies.add_parser(
        "stereo", help="NCC stereo on the real dVRK pairs: disparity and 3D errors",
        description="Match the hand-clicked left tips of ../shared/realdata/dvrk-stereo-tips "
                    "in the right images; disparity error against the clicks and 3D RMS after a "
                    "rigid fit to the robot's tip positions.")
    _add_out(st, "stereo")
    st.add_argument("--window", type=int, default=64, help="NCC window, px (default 64)")
    st.set_defaults(func=_cmd_stereo)
    le = studies.add_parser(
        "localize", help="tooltip localization: precision, recall, sides, ms/frame",
        description="The localizer on synthetic masks with known tips and on the real "
                    "CholecSeg8k frames (annotated tips), with the paper's protocol and a "
                    "distance variant. Writes localize.md, .json and overlays.")
    _add_out(le, "localize_eval")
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
    _add_out(sn, "station")
    sn.add_argument("--figures", default=None, help="write the picture into this folder")
    sn.set_defaults(func=_cmd_station)
    sb = studies.add_parser(
        "stability", help="delay/stiffness/gain/rate: stability region, step responses",
        description="The analysis variant of the loop linearized with Drake (AutoDiffXd): "
                    "spectral radius and dominant damping over latency, fixture stiffness, "
                    "servo gain and measurement rate; the largest stable gain; step "
                    "responses of the nonlinear variant. --json writes the contract "
                    "{operating_point, max_stable_gain}.")
    _add_scenario_args(sb)
    _add_out(sb, "stability")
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
    _add_out(sg, "segmentation")
    sg.add_argument("--synthetic", default=None, help="held-out image/mask folder")
    sg.add_argument("--weights", default=None, help="weights file (default: the shipped one)")
    sg.add_argument("--figures", default=None, help="also write the overlay sheet here")
    sg.set_defaults(func=_cmd_segmentation_eval)

    bn = sub.add_parser(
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

    instruct = sub.add_parser(
        "instruct", help="parse an AIT instruction phrase (e.g. \"zoom to 6 cm\")",
        description="Show the typed instruction a phrase becomes, or list the accepted phrases.")
    instruct.add_argument("phrase", nargs="*", help="the words of the instruction")
    instruct.add_argument("--list", action="store_true", help="list the accepted phrases")
    instruct.set_defaults(func=_cmd_instruct)

    loc = sub.add_parser(
        "localize", help="tool tips (and stereo 3D) from frames and their tool masks",
        description="Markerless tooltip localization (the paper's pipeline) on an image, a "
                    "folder or glob of images, or a video, with its tool masks; optional "
                    "stereo from the right views. Writes tips.json and overlay images.")
    loc.add_argument("input", metavar="IMAGE_OR_VIDEO", help="left frames")
    loc.add_argument("--mask", help="tool masks matching the frames (image, folder, glob or "
                                    "video; nonzero = tool); default: the segmenter's")
    loc.add_argument("--weights", help="segmenter weights when no --mask is given (default: "
                                       "models/unet_compact.pt)")
    loc.add_argument("--stereo", metavar="RIGHT", help="right frames, for disparities")
    loc.add_argument("--calibration", help="stereo calibration JSON (endo-drake calibrate): "
                                           "rectify the pairs and give 3D positions")
    _add_out(loc, "localize")
    loc.add_argument("--size", type=_localization_size, default=256,
                     help="side of the localization image, 32-4096 px; 0 for the full frame "
                          "(default 256)")
    loc.add_argument("--max-instruments", type=_count(1, 8), default=2)
    loc.add_argument("--max-tips", type=_count(1, 8), default=2)
    loc.add_argument("--no-overlays", dest="overlays", action="store_false",
                     help="do not write overlay images")
    loc.add_argument("--overlay-every", type=_count(1, 10**9), default=1, metavar="N",
                     help="write the overlay of every N-th frame (default 1)")
    loc.set_defaults(func=_cmd_localize)

    trk = sub.add_parser(
        "track", help="the perception chain on a video: segmenter, tips, stereo 3D, tip EKF",
        description="Run the loop's perception (segmentation area, U-Net, skeleton-graph "
                    "localizer, side identification, NCC stereo, tip EKF) on a recorded video "
                    "or image sequence. Writes DIR/tips.json (every frame's instruments, tips, "
                    "3D tips and the EKF's estimates), DIR/overlay.mp4 (or .avi) and "
                    "DIR/summary.txt (detections, stage timings).")
    trk.add_argument("left", metavar="LEFT",
                     help="left frames: a video, a folder or a quoted glob of images (sorted "
                          "by name); with --interleaved, one video of row-interleaved grabs")
    trk.add_argument("--right", metavar="RIGHT", help="right frames, in the same order")
    trk.add_argument("--interleaved", action="store_true",
                     help="LEFT holds row-interleaved stereo grabs (left view on even rows)")
    trk.add_argument("--rectified", metavar="FX,FY,CX,CY,BASELINE_M",
                     help="the views are rectified: the left camera (px) and baseline (m), "
                          "for 3D tips and the EKF")
    trk.add_argument("--calibration", help="stereo calibration JSON (endo-drake calibrate): "
                                           "rectify the views and give 3D tips")
    trk.add_argument("--weights", help="segmenter weights (default: models/unet_compact.pt; "
                                       "models/unet_endovis15.pt for da Vinci instruments)")
    trk.add_argument("--fps", type=_positive, default=None,
                     help="frame rate (default: the video's, else 25)")
    trk.add_argument("--every", type=_count(1, 10**9), default=1, metavar="N",
                     help="track every N-th frame (default 1)")
    trk.add_argument("--no-overlay", dest="overlay", action="store_false",
                     help="do not write the overlay video")
    trk.add_argument("--out", required=True, help="output folder")
    trk.set_defaults(func=_cmd_track, out_is_folder=True)

    cal = sub.add_parser(
        "calibrate", help="stereo calibration from chessboard images",
        description="Calibrate the stereo endoscope from chessboard views (separate left and "
                    "right images, or row-interleaved framegrabber frames) and write the JSON "
                    "that `localize --calibration` and the preprocessing read.")
    cal.add_argument("--left", help="left images (folder or glob)")
    cal.add_argument("--right", help="right images (folder or glob), in the same order")
    cal.add_argument("--interleaved", help="row-interleaved frames (left even rows)")
    cal.add_argument("--height", type=int, default=None,
                     help="rows of each view after upsampling interleaved frames "
                          "(default: the frame's height)")
    cal.add_argument("--pattern", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    cal.add_argument("--square-mm", type=_positive, default=1.1,
                     help="chessboard square side, mm (default 1.1, the paper's plate)")
    cal.add_argument("--out", default="calibration.json", help="output JSON")
    cal.set_defaults(func=_cmd_calibrate)

    ds = sub.add_parser(
        "dataset", help="render a synthetic segmentation set from the simulated station",
        description="Random endoscope and instrument poses in the simulated trainer (about 40 % "
                    "of frames without tools), domain randomization, images/ + masks/ PNG and a "
                    "manifest. Deterministic for a seed; parallel over processes.")
    ds.add_argument("--out", required=True, help="output folder")
    ds.set_defaults(out_is_folder=True)
    ds.add_argument("--frames", type=int, default=1000)
    ds.add_argument("--seed", type=int, default=0)
    ds.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    ds.add_argument("--raw-share", type=float, default=None,
                    help="fraction of frames left as the station renders them, without "
                         "image-space randomization (default: dataset.RAW_SHARE, 0.15; 1 for "
                         "the closed loop's look)")
    ds.add_argument("--task-share", type=float, default=None,
                    help="fraction of frames with both tools where the closed loop's scene has "
                         "them (the simulated surgeon's plan or the hold poses) and the scope "
                         "tilted up to 0.55 rad (default: dataset.TASK_SHARE, 0.25)")
    ds.add_argument("--steel-share", type=float, default=None,
                    help="fraction of chunks (25 frames) with light grey steel shafts instead "
                         "of black plastic (default: dataset.STEEL_SHAFT_SHARE, 0.5)")
    ds.add_argument("--near-share", type=float, default=None,
                    help="fraction of the randomly posed tools with their jaw tips 1.8-4 cm "
                         "from the lens, large in the view (default: dataset.NEAR_SHARE, 0.25)")
    ds.add_argument("--defocus-share", type=float, default=None,
                    help="fraction of frames with a depth of field: nearer than 5 cm blurred "
                         "(default: dataset.DEFOCUS_SHARE, 0.3)")
    ds.set_defaults(func=_cmd_dataset)

    tr = sub.add_parser(
        "train", help="train the U-Net on image/mask folders or videos with masks",
        description="Train the segmenter (soft IoU loss, SGD, LR halved every N epochs, flips) "
                    "on sets of image/mask pairs: folders of images/ + masks/ (or frames/ + "
                    "masks/ as ../shared/realdata's CholecSeg8k), a video with masks/NNNN.png "
                    "beside it (EndoVis'15; tool = label > 0), or a folder of such sets; "
                    "checkpoints (recording which frames were trained and validated on), "
                    "resume, validation IoU, log and loss curve in --out.")
    tr.add_argument("--data", required=True, action="append",
                    help="a training set (repeatable): folder, video with masks/ beside it, "
                         "or a folder of sets")
    tr.add_argument("--val", action="append", help="a validation set (repeatable)")
    tr.add_argument("--hold-out", action="append", metavar="SET",
                    help="validate on this set of the --data (a set's name: its folder, e.g. "
                         "dataset2) instead of training on it (repeatable)")
    tr.add_argument("--block", choices=["relu_bn", "bn_relu"], default=None,
                    help="layer order in each block: relu_bn (Conv-ReLU-BN, the paper's) or "
                         "bn_relu (Conv-BN-ReLU: no channel dies); default: the config's "
                         "(relu_bn), or with --init the file's (as for every option left "
                         "out)")
    tr.add_argument("--config", choices=["compact", "paper"], default="compact",
                    help="the architecture to start from (with --init: the file's)")
    tr.add_argument("--levels", type=int, default=None,
                    help="levels of the U-Net (default: the config's; compact 4, paper 5)")
    tr.add_argument("--channels", type=int, default=None,
                    help="channels of the first layer (default: the config's; compact 8, "
                         "paper 32); with --init from a narrower file of the same config, it "
                         "is widened (unet.widen: the same function, new channels to learn)")
    tr.add_argument("--context", type=_bins, default=None, metavar="B,B,...",
                    help="pyramid pooling at the bottleneck over b x b cells for each b "
                         "(e.g. 1,2,4; 'none': without; default: the config's, none)")
    tr.add_argument("--bottleneck-blocks", type=int, default=None, metavar="N",
                    help="N residual blocks (dilations 1, 2, 4, ...) at the bottleneck after "
                         "the context (default: the config's, none); with --init from a file "
                         "with fewer, the new ones start as the identity")
    tr.add_argument("--epochs", type=int, default=100)
    tr.add_argument("--lr", type=float, default=1e-2)
    tr.add_argument("--halve-every", type=int, default=10)
    tr.add_argument("--batch", type=int, default=4)
    tr.add_argument("--optimizer", choices=["sgd", "adam"], default="sgd")
    tr.add_argument("--device", default="cpu")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--resume", action="store_true", help="continue from --out/last.pt")
    tr.add_argument("--augment", action="store_true",
                    help="online augmentation of every batch: rotation about the disc's "
                         "centre, zoom, brightness, contrast, gamma, saturation, hue")
    tr.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                    help="validate and save an exponential moving average of the weights, "
                         "decay per step (e.g. 0.999; default 0: the weights themselves)")
    tr.add_argument("--soft-masks", action="store_true",
                    help="train towards each pixel's tool coverage (masks averaged to the "
                         "model's resolution) instead of the 0/1 mask")
    tr.add_argument("--ce-weight", type=float, default=0.0, metavar="W",
                    help="add W times the per-pixel cross-entropy to the soft IoU loss "
                         "(default 0: the paper's loss alone)")
    tr.add_argument("--init", default=None, metavar="WEIGHTS",
                    help="start from this weights file (fine-tuning)")
    tr.add_argument("--revive", action="store_true",
                    help="with --init: give the file's dead ReLU channels (BN variance ~0) "
                         "new weights before training (unet.revive_dead_channels)")
    _add_out(tr, "train")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("evaluate", help="evaluate a stage on a labelled set",
                        description="Evaluations on labelled data.")
    ev_sub = ev.add_subparsers(dest="what", metavar="WHAT", required=True)
    es = ev_sub.add_parser(
        "segmentation", help="tool IoU of the segmenter (and the tips from its masks)",
        description="Mean and pooled tool IoU of a weights file on sets of image/mask pairs "
                    "(renders, CholecSeg8k folders, EndoVis videos with masks/, or folders of "
                    "these), one line per set, and where a set has a tips.json (or --tips) "
                    "the tips the localizer finds in the predicted and in the true masks "
                    "(within 20 px at 720 px, closed jaws one tip); --json writes per frame.")
    _add_evaluation_data(es, "a set (repeatable): folder, video with masks/ beside it, or a "
                             "folder of sets", "(default: its tips.json, if any)")
    es.add_argument("--no-tips", action="store_true", help="IoU only")
    es.add_argument("--dead-channels", action="store_true",
                    help="also list the ReLU channels that never fire on these frames "
                         "(unet.dead_relu_channels)")
    es.add_argument("--json", default=None)
    es.set_defaults(func=_cmd_evaluate_segmentation)
    et = ev_sub.add_parser(
        "track", help="`endo-drake track` against clicked tips (EndoVis'15, dVRK pairs)",
        description="Run `endo-drake track` on a video with clicked tips (its tips.json "
                    "beside it: precision, recall, frames with a correct tip within 20 px at "
                    "720 px, closed jaws one tip) or on the dVRK stereo pairs (a folder with "
                    "annotations.json: left tips within 20 px at 720 px, their 3D positions' "
                    "RMS after a rigid fit to the robot's tip positions).")
    _add_evaluation_data(et, "a video (or its folder) with tips.json beside it, or the dVRK "
                             "folder (repeatable)", "(default: its tips.json)")
    et.add_argument("--no-overlay", dest="overlay", action="store_false",
                    help="do not write overlay videos")
    _add_out(et, "evaluate_track")
    et.add_argument("--json", default=None, help="write the scores and per-pair rows here")
    et.set_defaults(func=_cmd_evaluate_track)

    sim = sub.add_parser(
        "simulate", help="the closed loop in the simulated trainer: report, plots, replay",
        description="The simulated surgeon does the LASTT exercise while the endoscope tracks "
                    "the scenario's target (right hand) with the full vision loop (or an "
                    "oracle). Writes report.json, summary.txt, plots and replay.html (Meshcat) "
                    "to --out. Ctrl-C stops early and still writes the report.")
    _add_scenario_args(sim)
    _add_out(sim, "simulate")
    sim.add_argument("--duration", type=_positive, default=60.0,
                     help="simulated time, s (default: %(default)s)")
    _add_loop_args(sim, "replace the vision stages by the simulator's truth (--oracle alone: "
                        "oracle-2d, noisy projected tips; oracle-3d: exact s^c)")
    sim.add_argument("--instruct", type=_instruction, action="append", default=[],
                     metavar="TIME:PHRASE", help="an instruction at a time, e.g. "
                     "'20:zoom in' (repeatable)")
    sim.add_argument("--plant", choices=["arm", "ideal"], default="arm",
                     help="arm: the Virtuose arm in MultibodyPlant; ideal: the ideal RCM plant "
                          "(oracle only, no replay, fast)")
    sim.add_argument("--weights", default=None, metavar="FILE",
                     help="the segmenter's weights (default: the shipped models/unet_compact.pt"
                          "; e.g. a candidate of models/README.md)")
    sim.set_defaults(func=_cmd_simulate)

    hw = sub.add_parser(
        "hardware", help="the closed loop through the hardware station (LCM + camera)",
        description="The unchanged controller on the hardware station: the robot's status "
                    "and commands over LCM (scenario.hardware; stations.link documents the "
                    "messages), the camera over LCM or from the framegrabber. --sim-driver "
                    "runs the simulated robot driver on the same link in this process; "
                    "without it the loop runs in real time against the robot's driver; "
                    "--replay reruns a recorded session through the controller offline.")
    _add_scenario_args(hw)
    _add_out(hw, "hardware")
    mode = hw.add_mutually_exclusive_group()
    mode.add_argument("--sim-driver", action="store_true",
                      help="run the simulated robot driver (the simulation station speaking "
                           "only LCM) on the same link")
    mode.add_argument("--replay", default=None, metavar="SESSION",
                      help="rerun a recorded session (a folder written by --record)")
    hw.add_argument("--record", default=None, metavar="DIR",
                    help="record the session (LCM log of the robot channels + the video)")
    hw.add_argument("--duration", type=_positive, default=None,
                    help="s (default: 60, or the whole recorded session with --replay)")
    _add_loop_args(hw, "with --sim-driver: the simulated driver's truth instead of the vision "
                       "stages (tests the link fast)")
    hw.set_defaults(func=_cmd_hardware)

    sw = sub.add_parser(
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
    sw.add_argument("--seeds", default="0", help="seeds of each grid point (default 0)")
    sw.add_argument("--duration", type=_positive, default=30.0, help="s per run")
    sw.add_argument("--oracle", choices=["none", "oracle-2d", "oracle-3d"],
                    default="oracle-2d")
    sw.add_argument("--plant", choices=["arm", "ideal"], default="ideal")
    sw.add_argument("--method", choices=["ibvs", "ibvs_dc", "ibvs_3d", "pbvs", "hybrid"],
                    default=None)
    sw.add_argument("--workers", type=int, default=2, help="local processes (default 2)")
    sw.add_argument("--scheduler", default=None, help="a Dask scheduler, tcp://HOST:PORT")
    sw.add_argument("--no-resume", action="store_true", help="ignore an existing table")
    sw.add_argument("--weights", default=None, metavar="FILE",
                    help="the full-vision loop's segmenter weights (default: the shipped file)")
    _add_out(sw, "sweep")
    sw.set_defaults(func=_cmd_sweep)

    from endo_drake.faults import FAULTS
    cp = sub.add_parser(
        "campaign", help="randomized closed-loop runs with faults injected, local or Dask",
        description="Each run draws a surgeon, a start pose and faults at random times from "
                    "the library (" + ", ".join(FAULTS) + "), and is scored for crashes, "
                    "safety (tip speed within 2 %, RCM, workspace, NaN), motion on invalid "
                    "data and each fault's recovery: --out/campaign.json, campaign.png. "
                    "Exit code 1 when a run crashed or broke a safety bound.")
    cp.add_argument("--runs", type=int, required=True, help="number of runs")
    cp.add_argument("--duration", type=_positive, default=20.0, help="s per run (>= 5)")
    cp.add_argument("--faults", default=None, metavar="NAME,...",
                    help="the faults to draw from (default: all that the loop can take)")
    cp.add_argument("--plant", choices=["arm", "ideal"], default="arm")
    cp.add_argument("--oracle", choices=["none", "oracle-2d", "oracle-3d"],
                    default="oracle-2d", help="none: full vision (the image faults)")
    cp.add_argument("--seed", type=int, default=0, help="the campaign's seed")
    cp.add_argument("--hardware", action="store_true",
                    help="through the hardware station and the simulated driver on LCM "
                         "(memq): the link faults")
    cp.add_argument("--scenario", default="default", help="scenario name or YAML path")
    cp.add_argument("--workers", type=int, default=2, help="local processes (default 2)")
    cp.add_argument("--scheduler", default=None, help="a Dask scheduler, tcp://HOST:PORT")
    _add_out(cp, "campaign")
    cp.set_defaults(func=_cmd_campaign)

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


if __name__ == "__main__":
    sys.exit(main())
