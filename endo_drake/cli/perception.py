"""The perception jobs on recorded frames: `endo-drake localize` (tips from frames and
masks), `track` (the loop's perception chain on a video) and `calibrate` (stereo).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from endo_drake.cli.common import Progress, add_out, count, localization_size, positive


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
    progress = Progress(count_frames(args.input), "localize")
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
        if args.shaft_diameter_mm and (intrinsics is None
                                        or not (args.right or args.interleaved)):
            raise track.TrackError("--shaft-diameter-mm checks the stereo disparities: it "
                                   "needs the right view (--right or --interleaved) and the "
                                   "rectified camera (--rectified or --calibration)")
        fps = args.fps or source.fps or 25.0
        segmenter = Segmenter.load(args.weights)
        tracker = track.Tracker(segmenter, intrinsics, rectifier,
                                None if args.interleaved else calib, fps,
                                shaft_diameter_m=(args.shaft_diameter_mm / 1000.0
                                                  if args.shaft_diameter_mm else None),
                                complete_masks=args.complete_masks)
    except (track.TrackError, FrameSourceError, CalibrationError, WeightsError) as e:
        return fail(str(e))
    progress = Progress(None if source.count is None else -(-source.count // args.every),
                        "track")

    def step(done, total, record):
        found = sum(len(i["tips"]) for i in record.instruments)
        progress.step(f"{record.source}: {record.status}, {found} tips")

    inputs = {"left": args.left, "right": args.right, "interleaved": args.interleaved,
              "weights": args.weights or "models/unet_compact.pt",
              "rectified": args.rectified, "calibration": args.calibration,
              "shaft_diameter_mm": args.shaft_diameter_mm,
              "complete_masks": args.complete_masks}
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
    progress = Progress(len(lefts), "chessboards")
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


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `localize`, `track` and `calibrate`."""
    loc = subparsers.add_parser(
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
    add_out(loc, "localize")
    loc.add_argument("--size", type=localization_size, default=256,
                     help="side of the localization image, 32-4096 px; 0 for the full frame "
                          "(default 256)")
    loc.add_argument("--max-instruments", type=count(1, 8), default=2)
    loc.add_argument("--max-tips", type=count(1, 8), default=2)
    loc.add_argument("--no-overlays", dest="overlays", action="store_false",
                     help="do not write overlay images")
    loc.add_argument("--overlay-every", type=count(1, 10**9), default=1, metavar="N",
                     help="write the overlay of every N-th frame (default 1)")
    loc.set_defaults(func=_cmd_localize)

    trk = subparsers.add_parser(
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
    trk.add_argument("--shaft-diameter-mm", type=positive, default=None, metavar="MM",
                     help="the instruments' shaft diameter (e.g. 8 for da Vinci, 5 for most "
                          "laparoscopic tools): a disparity more than a factor 1.35 from the "
                          "one the shaft's apparent width implies is refused (default: no "
                          "check)")
    trk.add_argument("--complete-masks", action=argparse.BooleanOptionalAction, default=True,
                     help="grow each part of the segmenter's mask into the pixels beside it "
                          "of its colour and not its surround's (vision.mask_completion: a "
                          "wide shaft the segmenter marked in strips; the default, as in the "
                          "loop's camera.complete_masks); --no-complete-masks: the mask as "
                          "the segmenter gives it")
    trk.add_argument("--fps", type=positive, default=None,
                     help="frame rate (default: the video's, else 25)")
    trk.add_argument("--every", type=count(1, 10**9), default=1, metavar="N",
                     help="track every N-th frame (default 1)")
    trk.add_argument("--no-overlay", dest="overlay", action="store_false",
                     help="do not write the overlay video")
    trk.add_argument("--out", required=True, help="output folder")
    trk.set_defaults(func=_cmd_track, out_is_folder=True)

    cal = subparsers.add_parser(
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
    cal.add_argument("--square-mm", type=positive, default=1.1,
                     help="chessboard square side, mm (default 1.1, the paper's plate)")
    cal.add_argument("--out", default="calibration.json", help="output JSON")
    cal.set_defaults(func=_cmd_calibrate)
