"""The segmenter's data and training: `endo-drake dataset` (a synthetic set), `train`
(the U-Net) and `evaluate` (segmentation and tracking on labelled sets).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from endo_drake.cli.common import (
    add_evaluation_data,
    add_out,
    check_output_folder,
    count,
    positive,
)

if TYPE_CHECKING:
    from endo_drake.vision.augmentation import Augmentation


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


def _cmd_average_weights(args: argparse.Namespace) -> int:
    from endo_drake.vision.segmentation import average_weights
    out = Path(args.out)
    if out.is_dir():
        raise ValueError(f"--out {out}: a folder; give the weights file to write")
    coefficients = None
    if args.coefficients is not None:
        try:
            coefficients = [float(c) for c in args.coefficients.split(",")]
        except ValueError:
            raise ValueError(f"--coefficients {args.coefficients!r}: give numbers separated "
                             f"by commas, one per weights file") from None
    path = average_weights(args.weights, out, coefficients)
    how = "" if coefficients is None else f" (coefficients {args.coefficients})"
    print(f"{path}: the average of {len(args.weights)} weights files{how}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    import dataclasses

    from endo_drake.vision.datasets import find_sets, load_set, split_sources
    from endo_drake.vision.train import TrainConfig, train
    from endo_drake.vision.unet import CONFIGS
    augmentation = _augmentation(args)  # its ranges checked before any frame is read
    # and the loss's and the schedule's (TrainConfig refuses values out of range)
    config = TrainConfig(epochs=args.epochs, lr=args.lr, halve_every=args.halve_every,
                         batch=args.batch, device=args.device, seed=args.seed,
                         optimizer=args.optimizer, augment=args.augment,
                         augmentation=augmentation, distractors=args.distractors,
                         tool_recolour=args.tool_recolour, surfaces=args.surfaces,
                         keep_epochs=args.keep_epochs,
                         ema_decay=args.ema, soft_masks=args.soft_masks,
                         ce_weight=args.ce_weight, small_part_weight=args.small_part_weight,
                         small_part_fraction=args.small_part_fraction, revive=args.revive)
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
        block=args.block or base.block,
        full_res_convs=args.full_res_convs or base.full_res_convs,
        input_size=args.input_size or base.input_size)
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
              "init": None if args.init is None else str(args.init),
              "augmentation": (dataclasses.asdict(augmentation) if args.augment else None),
              "loss": {"ce_weight": args.ce_weight, "small_part_weight": args.small_part_weight,
                       "small_part_fraction": args.small_part_fraction},
              "painted": {"surfaces": args.surfaces, "distractors": args.distractors,
                          "tool_recolour": args.tool_recolour}}
    sets = ", ".join(f"{r['source']} ({len(r['frames'])})" for r in record["trained_on"])
    print(f"training {args.config} on {len(X)} frames: {sets}"
          + (f"; validating on {len(val_pairs)}: " + ", ".join(
              f"{r['source']} ({len(r['frames'])})" for r in record["validated_on"])
             if val_pairs else ""), file=sys.stderr)
    log = train(X, Y, args.out, model_config, config,
                val_images=val[0], val_masks=val[1], resume=args.resume,
                init_weights=args.init, record=record)
    last = log[-1]
    print(f"epoch {last['epoch']}: loss {last['loss']:.4f}"
          + (f", validation IoU {last['val_iou']:.3f}" if "val_iou" in last else "")
          + f"; weights: {Path(args.out) / 'best.pt'}")
    return 0


def _augmentation(args: argparse.Namespace) -> Augmentation:
    """The online augmentation's ranges of `train`'s flags (ValueError: a range without
    --augment, or out of its bounds)."""
    import math

    from endo_drake.vision.augmentation import Augmentation
    given = [flag for flag, value in (("--zoom-share", args.zoom_share),
                                      ("--max-zoom", args.max_zoom),
                                      ("--max-rotation-deg", args.max_rotation_deg),
                                      ("--no-photometric", args.no_photometric or None))
             if value is not None]
    if given and not args.augment:
        raise ValueError(f"{', '.join(given)} set(s) the online augmentation: add --augment")
    base = Augmentation()
    aug = Augmentation(
        zoom_share=base.zoom_share if args.zoom_share is None else args.zoom_share,
        max_zoom=base.max_zoom if args.max_zoom is None else args.max_zoom,
        max_rotation=(base.max_rotation if args.max_rotation_deg is None
                      else math.radians(args.max_rotation_deg)))
    return aug.geometric_only() if args.no_photometric else aug


def _cmd_evaluate_segmentation(args: argparse.Namespace) -> int:
    import contextlib
    import json

    from endo_drake.analysis.segmentation_eval import evaluate_folder, format_table
    from endo_drake.vision.datasets import find_sets
    from endo_drake.vision.segmentation import Segmenter
    if args.tips and len(args.data) != 1:
        raise ValueError("--tips goes with one --data (each set of several has its own "
                         "tips.json)")
    if args.truth_offsets < 0:
        raise ValueError(f"--truth-offsets must be >= 0, got {args.truth_offsets}")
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
                tips=False if args.no_tips else (args.tips or True), progress=True,
                truth_offsets=args.truth_offsets)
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
        if "truth_offsets_skipped" in r:
            print(f"{name}: --truth-offsets: {r['truth_offsets_skipped']}")
        if "truth_offsets" in r:
            best = r["best_truth_offset"]
            line = ", ".join(f"{k:+d}: {v:.3f}" for k, v in r["truth_offsets"].items()
                             if v is not None)
            print(f"{name}: pooled IoU of frame t's prediction with the truth of frame t+k "
                  f"({line or 'no tool in any frame'}); best at k = "
                  + ("none" if best is None else f"{best:+d}"))
        if r["mean_iou"] is not None:
            print(f"{name}: {r['frames']} frames: mean tool IoU {r['mean_iou']:.3f}, pooled "
                  f"{r['pooled_iou']:.3f}")
    return 0


def _cmd_evaluate_track(args: argparse.Namespace) -> int:
    import json

    from endo_drake.analysis import track_eval
    if args.tips and len(args.data) != 1:
        raise ValueError("--tips goes with one --data (each video has its own tips.json)")
    if args.true_masks and args.weights:
        raise ValueError("--true-masks replaces the segmenter: --weights has no use with it")
    for data in args.data:
        if (args.true_masks or args.truth_shift) and (Path(data) / "annotations.json").is_file():
            raise ValueError(f"{data}: --true-masks and --truth-shift are for videos with "
                             "masks/ and tips.json, not the dVRK pairs")
    out = check_output_folder(args.out)
    rows = {}
    for data in args.data:
        path = Path(data)
        name = path.name if path.is_dir() else f"{path.parent.name}_{path.stem}"
        folder = out / name if len(args.data) > 1 else out
        if (path / "annotations.json").is_file():
            r = track_eval.evaluate_dvrk(path, args.weights, folder, overlay=args.overlay,
                                         shaft_diameter_mm=args.shaft_diameter_mm,
                                         complete_masks=args.complete_masks)
            print(f"{path}: {r['correct']}/{r['pairs']} left tips within "
                  f"{r['correct_within_px']:.1f} px (median error {r['median_error_px']:.1f} "
                  f"px); 3D RMS after a rigid fit to the robot: "
                  + (f"{r['rms_mm']:.2f} mm over {r['correct_with_3d']} tips"
                     if r["rms_mm"] is not None else "too few tips")
                  + f" (hand clicks: {r['hand_clicks_rms_mm']:.2f} mm)")
        else:
            video = path / "video.avi" if path.is_dir() else path
            r = track_eval.evaluate_video(video, args.weights, folder, tips=args.tips,
                                          overlay=args.overlay, true_masks=args.true_masks,
                                          truth_shift=args.truth_shift,
                                          complete_masks=args.complete_masks)
            t = r["tips"]
            shifted = f" against the clicks of frame t{args.truth_shift:+d}" \
                if args.truth_shift else ""
            print(f"{video}: {r['frames']} frames{shifted}: tips precision {t['precision']:.3f}, "
                  f"recall {t['recall']:.3f}, frames with a correct tip "
                  f"{t['frames_with_a_correct_tip']:.3f}, sides {t['side_accuracy']:.3f} "
                  f"(within {t['tolerance_px']:.0f} px); {r['timings_ms']['total']['median']}"
                  f" ms a frame (median)")
            if r["failed_frames"]:
                first = r["failed_frames"][0]
                print(f"{video}: {len(r['failed_frames'])} of {r['frames']} frames failed, "
                      f"scored as without tips (the first: frame {first['index']}, "
                      f"{first['status']})")
        rows[str(path)] = r
    if args.json:
        weights = "true masks" if args.true_masks else str(args.weights or "shipped")
        Path(args.json).write_text(json.dumps({"weights": weights,
                                               "sets": rows}, indent=1) + "\n")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `dataset`, `train`, `average-weights` and `evaluate`."""
    ds = subparsers.add_parser(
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

    tr = subparsers.add_parser(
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
    tr.add_argument("--full-res-convs", type=int, choices=(1, 2), default=None,
                    help="3x3 convolutions of the two full-resolution blocks (default: the "
                         "config's, 2; 1: a 5-level compact model at about the 4-level one's "
                         "time); with --init from a file with 2, its other layers are kept")
    tr.add_argument("--input-size", type=count(32, 1024), default=None, metavar="PX",
                    help="the side of the square the model segments, px (default: the "
                         "config's, 256, or the --init file's; a multiple of 2^(levels - 1)): "
                         "larger resolves thinner jaws at more time a frame")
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
    tr.add_argument("--zoom-share", type=float, default=None, metavar="S",
                    help="with --augment: the share of frames zoomed in, 0-1 (default 0.3)")
    tr.add_argument("--max-zoom", type=float, default=None, metavar="Z",
                    help="with --augment: the largest zoom, the view's side over the zoomed "
                         "view's (default 1.6; 2.5: tools up to 2.5 times as large)")
    tr.add_argument("--max-rotation-deg", type=float, default=None, metavar="DEG",
                    help="with --augment: rotations of up to +-DEG about the disc's centre "
                         "(default 180; 0: none)")
    tr.add_argument("--no-photometric", action="store_true",
                    help="with --augment: rotation and zoom only, no brightness, contrast, "
                         "gamma, saturation or hue change")
    tr.add_argument("--distractors", type=float, default=0.0, metavar="SHARE",
                    help="paint bright tissue (white fat, fascia, glare; labelled "
                         "background) over this share of the frames, 0-1 (default 0)")
    tr.add_argument("--tool-recolour", type=float, default=0.0, metavar="SHARE",
                    help="give the tools (or a part of them: jaws) of this share of the "
                         "frames another colour, darker or brighter and tinted, 0-1 "
                         "(default 0)")
    tr.add_argument("--surfaces", type=float, default=0.0, metavar="SHARE",
                    help="paint the background of this share of the frames anew: its own "
                         "structure in random colours, or a fresh random surface under the "
                         "render's light, some with the tools' shadow, 0-1 (default 0)")
    tr.add_argument("--keep-epochs", action="store_true",
                    help="also save every epoch's weights as --out/epoch_NN.pt")
    tr.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                    help="validate and save an exponential moving average of the weights, "
                         "decay per step (e.g. 0.999; default 0: the weights themselves)")
    tr.add_argument("--soft-masks", action="store_true",
                    help="train towards each pixel's tool coverage (masks averaged to the "
                         "model's resolution) instead of the 0/1 mask")
    tr.add_argument("--ce-weight", type=float, default=0.0, metavar="W",
                    help="add W times the per-pixel cross-entropy to the soft IoU loss "
                         "(default 0: the paper's loss alone)")
    tr.add_argument("--small-part-weight", type=float, default=1.0, metavar="W",
                    help="with --ce-weight: the pixels of small tool parts (a jaw's end at "
                         "the rim, a tool entering the view) weigh W in the cross-entropy "
                         "(default 1: as every pixel)")
    tr.add_argument("--small-part-fraction", type=float, default=0.005, metavar="F",
                    help="a tool part is small below this share of the image's area "
                         "(default 0.005: 328 px at 256x256)")
    tr.add_argument("--init", default=None, metavar="WEIGHTS",
                    help="start from this weights file (fine-tuning)")
    tr.add_argument("--revive", action="store_true",
                    help="with --init: give the file's dead ReLU channels (BN variance ~0) "
                         "new weights before training (unet.revive_dead_channels)")
    add_out(tr, "train")
    tr.set_defaults(func=_cmd_train)

    av = subparsers.add_parser(
        "average-weights", help="average weights files of one config (the epochs of a run)",
        description="Write the average of two or more weights files of one U-Net config "
                    "(every weight and BatchNorm statistic averaged): e.g. the --keep-epochs "
                    "files of a fine-tune and the file it started from. The result loads as "
                    "any weights file (--weights).")
    av.add_argument("weights", nargs="+", metavar="WEIGHTS", help="weights files (two or more)")
    av.add_argument("--out", required=True, metavar="FILE", help="the averaged weights file")
    av.add_argument("--coefficients", metavar="W,W,...",
                    help="one positive weight per file, normalized to sum 1 (default: equal; "
                         "2,1: two thirds of the first file, one third of the second)")
    av.set_defaults(func=_cmd_average_weights)

    ev = subparsers.add_parser("evaluate", help="evaluate a stage on a labelled set",
                               description="Evaluations on labelled data.")
    ev_sub = ev.add_subparsers(dest="what", metavar="WHAT", required=True)
    es = ev_sub.add_parser(
        "segmentation", help="tool IoU of the segmenter (and the tips from its masks)",
        description="Mean and pooled tool IoU of a weights file on sets of image/mask pairs "
                    "(renders, CholecSeg8k folders, EndoVis videos with masks/, or folders of "
                    "these), one line per set, and where a set has a tips.json (or --tips) "
                    "the tips the localizer finds in the predicted and in the true masks "
                    "(within 20 px at 720 px, closed jaws one tip); --json writes per frame.")
    add_evaluation_data(es, "a set (repeatable): folder, video with masks/ beside it, or a "
                             "folder of sets", "(default: its tips.json, if any)")
    es.add_argument("--no-tips", action="store_true", help="IoU only")
    es.add_argument("--dead-channels", action="store_true",
                    help="also list the ReLU channels that never fire on these frames "
                         "(unet.dead_relu_channels)")
    es.add_argument("--truth-offsets", type=int, default=0, metavar="N",
                    help="for videos: the pooled IoU of each frame's prediction with the true "
                         "masks of the frames up to N before and after it, to see whether the "
                         "truth is time-aligned with the video (best at offset 0)")
    es.add_argument("--json", default=None)
    es.set_defaults(func=_cmd_evaluate_segmentation)
    et = ev_sub.add_parser(
        "track", help="`endo-drake track` against clicked tips (EndoVis'15, dVRK pairs)",
        description="Run `endo-drake track` on a video with clicked tips (its tips.json "
                    "beside it: precision, recall, frames with a correct tip within 20 px at "
                    "720 px, closed jaws one tip) or on the dVRK stereo pairs (a folder with "
                    "annotations.json: left tips within 20 px at 720 px, their 3D positions' "
                    "RMS after a rigid fit to the robot's tip positions).")
    add_evaluation_data(et, "a video (or its folder) with tips.json beside it, or the dVRK "
                             "folder (repeatable)", "(default: its tips.json)")
    et.add_argument("--no-overlay", dest="overlay", action="store_false",
                    help="do not write overlay videos")
    et.add_argument("--true-masks", action="store_true",
                    help="the video's own masks (masks/NNNN.png beside it, tool = label > 0) "
                         "in place of the segmenter: what the localizer, stereo and EKF make "
                         "of perfect masks (the lost-jaws rule off)")
    et.add_argument("--shaft-diameter-mm", type=positive, default=None, metavar="MM",
                    help="the dVRK pairs' stereo with `track --shaft-diameter-mm` (8: the "
                         "da Vinci shaft); videos without a right view have no stereo to check")
    et.add_argument("--complete-masks", action=argparse.BooleanOptionalAction, default=True,
                    help="`track --complete-masks` (the default): each part of the "
                         "segmenter's mask grown into the pixels beside it of its colour; "
                         "--no-complete-masks: the mask as the segmenter gives it")
    et.add_argument("--truth-shift", type=int, default=0, metavar="K",
                    help="a diagnostic: score frame t against the clicks of frame t+K, for "
                         "truth that is not time-aligned with its video (see `evaluate "
                         "segmentation --truth-offsets`); the figures that count use 0")
    add_out(et, "evaluate_track")
    et.add_argument("--json", default=None, help="write the scores and per-pair rows here")
    et.set_defaults(func=_cmd_evaluate_track)
