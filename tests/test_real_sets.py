"""Sets of real frames for training and evaluation: videos with per-frame masks (the EndoVis'15
layout), folders of sets, held-out sets, the checkpoint's record of its frames, the tips from
the masks, and the block order whose channels do not die."""

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch

from endo_drake.analysis.segmentation_eval import evaluate_folder, merge_close_tips
from endo_drake.cli import main
from endo_drake.paths import MODELS_DIR, REALDATA_DIR
from endo_drake.vision.datasets import (
    DatasetError,
    find_pairs,
    find_sets,
    iter_pairs,
    load_set,
    split_sources,
)
from endo_drake.vision.segmentation import Segmenter
from endo_drake.vision.train import TrainConfig, train
from endo_drake.vision.unet import COMPACT, UNet, dead_relu_channels

W, H = 96, 72  # a full-frame video (no content disc), as EndoVis


def _frame(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame k: a tissue-coloured field with a dark shaft from the left edge to a tip that
    moves with k; the label image: 2 = shaft, 1 = jaws (tool = label > 0)."""
    img = np.full((H, W, 3), (90, 110, 170), np.uint8)
    img += (np.arange(W, dtype=np.uint8)[None, :, None] // 4)
    tip = (40 + 4 * k, 30 + 2 * k)
    cv2.line(img, (0, 20), tip, (40, 40, 40), 7)
    label = np.zeros((H, W), np.uint8)
    cv2.line(label, (0, 20), tip, 2, 7)
    cv2.circle(label, tip, 4, 1, -1)
    cv2.circle(img, tip, 4, (60, 60, 60), -1)
    return img, label


def _video_set(root, frames: int = 5, masks: int | None = None, name: str = "video.avi"):
    root.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(root / name), cv2.VideoWriter_fourcc(*"MJPG"), 25, (W, H))
    assert writer.isOpened()
    (root / "masks").mkdir(exist_ok=True)
    tips = {}
    for k in range(frames):
        img, label = _frame(k)
        writer.write(img)
        if k < (frames if masks is None else masks):
            cv2.imwrite(str(root / "masks" / f"{k:04d}.png"), label)
            tip = (40 + 4 * k, 30 + 2 * k)
            tips[f"{k:04d}"] = [{"instrument": 0, "side": "left",
                                 "tips": [[tip[0] + 3, tip[1]], [tip[0] + 4, tip[1] + 1]]}]
    writer.release()
    (root / "tips.json").write_text(json.dumps({"image_size": [W, H], "frames": tips}))
    return root


def test_a_video_with_masks_is_a_set_of_pairs(tmp_path):
    root = _video_set(tmp_path / "dataset1")
    pairs = find_pairs(root)
    assert [p.frame for p in pairs] == [0, 1, 2, 3, 4]
    assert pairs[0].source == "dataset1" and pairs[2].label == "dataset1/0002"
    assert find_pairs(root / "video.avi") == pairs  # the video names its folder's set
    seen = list(iter_pairs(pairs[1:4:2]))  # frames 1 and 3: decoded forward, 2 skipped
    for (pair, image, mask), k in zip(seen, (1, 3), strict=True):
        assert pair.frame == k and image.shape == (H, W, 3) and mask.shape == (H, W)
        _, label = _frame(k)
        np.testing.assert_array_equal(mask, label)
        # the decoded frame is frame k (MJPG is lossy: compare with k's and its neighbours')
        err = [np.abs(image.astype(int) - _frame(j)[0].astype(int)).mean() for j in range(5)]
        assert int(np.argmin(err)) == k
    X, Y = load_set(pairs, 64)
    assert X.shape == (5, 3, 64, 64) and Y.shape == (5, 64, 64) and set(np.unique(Y)) == {0, 1}
    # a step back in the order reopens the video
    assert [p.frame for p, _, _ in iter_pairs([pairs[3], pairs[0]])] == [3, 0]


def test_video_set_errors_name_the_file_and_frame(tmp_path):
    root = _video_set(tmp_path / "d", frames=3)
    cv2.imwrite(str(root / "masks" / "0007.png"), np.zeros((H, W), np.uint8))
    with pytest.raises(DatasetError, match=r"0007.png: frame 7, but .*video.avi has 3 frames"):
        find_pairs(root)
    (root / "masks" / "0007.png").unlink()
    cv2.imwrite(str(root / "masks" / "0001.png"), np.zeros((H + 1, W), np.uint8))
    with pytest.raises(DatasetError, match=r"d/0001: image .* frame 1\) and mask"):
        list(iter_pairs(find_pairs(root)))
    (root / "masks" / "x.png").write_bytes(b"")
    with pytest.raises(DatasetError, match="must be frame numbers"):
        find_pairs(root)
    with pytest.raises(DatasetError, match="no such folder or video"):
        find_pairs(tmp_path / "nothing")


def test_folders_of_sets_and_held_out_sets(tmp_path):
    _video_set(tmp_path / "all" / "dataset1", frames=3)
    _video_set(tmp_path / "all" / "dataset2", frames=2)
    pairs = find_pairs(tmp_path / "all")
    assert [p.label for p in pairs] == ["dataset1/0000", "dataset1/0001", "dataset1/0002",
                                        "dataset2/0000", "dataset2/0001"]
    kept, held = split_sources(pairs, ["dataset2"])
    assert len(kept) == 3 and [p.source for p in held] == ["dataset2", "dataset2"]
    with pytest.raises(DatasetError, match=r"no set named dataset9.*dataset1, dataset2"):
        split_sources(pairs, ["dataset9"])
    # the same set given twice keeps both, under different names
    twice = find_sets([tmp_path / "all" / "dataset2", tmp_path / "all" / "dataset2"])
    assert [p.source for p in twice] == ["dataset2"] * 2 + ["dataset2~2"] * 2


def test_fine_tune_cli_records_its_frames_and_holds_out_a_video(tmp_path, capsys):
    _video_set(tmp_path / "all" / "dataset1", frames=4)
    _video_set(tmp_path / "all" / "dataset2", frames=3)
    _video_set(tmp_path / "other", frames=2)
    out = tmp_path / "run"
    assert main(["train", "--data", str(tmp_path / "all"), "--data", str(tmp_path / "other"),
                 "--hold-out", "dataset2", "--init", str(MODELS_DIR / "unet_compact.pt"),
                 "--epochs", "1", "--optimizer", "adam", "--lr", "1e-4", "--out",
                 str(out)]) == 0
    data = torch.load(out / "best.pt", weights_only=True)
    trained = {r["source"]: r["frames"] for r in data["trained_on"]}
    assert trained == {"dataset1": ["0000", "0001", "0002", "0003"],
                       "other": ["0000", "0001"]}
    assert [(r["source"], r["frames"]) for r in data["validated_on"]] == [
        ("dataset2", ["0000", "0001", "0002"])]
    assert data["init"].endswith("unet_compact.pt") and "val_iou" in data["log"][-1]
    assert data["augmentation"] is None  # no --augment
    # the file's config is kept (options left out take the --init file's values)
    assert Segmenter.load(out / "best.pt").model.config == Segmenter.load().model.config
    assert "on 6 frames: dataset1 (4), other (2); validating on 3: dataset2 (3)" in (
        capsys.readouterr().err)
    assert main(["train", "--data", str(tmp_path / "all"), "--hold-out", "dataset1",
                 "--hold-out", "dataset2", "--out", str(tmp_path / "r2")]) == 2
    assert "leaves no frames to train on" in capsys.readouterr().err
    # from scratch with the block order that does not die
    assert main(["train", "--data", str(tmp_path / "other"), "--block", "bn_relu", "--levels",
                 "3", "--epochs", "1", "--out", str(tmp_path / "r3")]) == 0
    config = Segmenter.load(tmp_path / "r3" / "best.pt").model.config
    assert config.block == "bn_relu" and config.levels == 3


def test_evaluate_scores_iou_and_the_tips_from_the_masks(tmp_path, capsys):
    root = _video_set(tmp_path / "dataset1", frames=4)
    seg = Segmenter.load()
    r = evaluate_folder(seg, root)
    assert r["frames"] == 4 and len(r["per_frame"]) == 4 and 0.0 <= r["pooled_iou"] <= 1.0
    tips = r["tips"]
    assert tips["frames_scored"] == 4
    # on the true masks the localizer finds each frame's one tip (closed jaws: one)
    assert tips["true_masks"]["recall"] == 1.0 and tips["true_masks"]["tp"] == 4
    assert main(["evaluate", "segmentation", "--data", str(root), "--data", str(root),
                 "--json", str(tmp_path / "e.json")]) == 0
    text = capsys.readouterr().out
    assert "dataset1~2" in text and "tips from predicted masks" in text
    data = json.loads((tmp_path / "e.json").read_text())
    assert set(data["sets"]) == {"dataset1", "dataset1~2"}
    assert main(["evaluate", "segmentation", "--data", str(root), "--data", str(root),
                 "--tips", str(root / "tips.json")]) == 2
    assert main(["evaluate", "segmentation", "--data", str(root), "--no-tips",
                 "--dead-channels", "--json", str(tmp_path / "d.json")]) == 0
    assert "ReLU channels that never fire on these 4 frames:" in capsys.readouterr().out
    data = json.loads((tmp_path / "d.json").read_text())
    assert "tips" not in data and set(data["dead_relu_channels"]) >= {"down.0.1"}


def test_evaluate_finds_a_truth_that_is_not_time_aligned_with_its_video(tmp_path, capsys):
    """--truth-offsets: masks/NNNN.png drawn on frame NNNN + 2 (what dataset2's truth looks
    like, README "Run it on your own video"); a segmenter that sees frame t matches the truth
    of frame t - 2 best."""
    root = _video_set(tmp_path / "shifted", frames=8)
    for k in range(8):  # each mask replaced by the label of two frames later
        cv2.imwrite(str(root / "masks" / f"{k:04d}.png"), _frame(k + 2)[1])

    class DarkPixels:  # the tool is what is dark in the frame itself
        def predict(self, bgr):
            return bgr.max(axis=2) < 75

    r = evaluate_folder(DarkPixels(), root, tips=False, truth_offsets=3)
    assert set(r["truth_offsets"]) == set(range(-3, 4)) and r["best_truth_offset"] == -2
    assert r["truth_offsets"][-2] > r["truth_offsets"][0] + 0.1
    assert "truth_offsets" not in evaluate_folder(DarkPixels(), root, tips=False)
    assert main(["evaluate", "segmentation", "--data", str(root), "--no-tips",
                 "--truth-offsets", "2"]) == 0
    assert "best at k = -2" in capsys.readouterr().out
    assert main(["evaluate", "segmentation", "--data", str(root), "--truth-offsets", "-1"]) == 2
    # a missing mask leaves a gap: no offsets, and it is said
    (root / "masks" / "0004.png").unlink()
    r = evaluate_folder(DarkPixels(), root, tips=False, truth_offsets=3)
    assert "truth_offsets" not in r and "3 -> 5" in r["truth_offsets_skipped"]


def test_offset_ious_of_short_and_toolless_clips():
    from endo_drake.analysis.segmentation_eval import offset_ious
    masks = np.zeros((4, 6, 6), bool)
    masks[:, 2:4, 2:4] = True
    by_offset = offset_ious(masks, masks, 5)  # offsets beyond the clip's length: no frames
    assert by_offset[0] == 1.0 and by_offset[4] is None and by_offset[-5] is None
    assert by_offset[3] == 1.0  # one frame against one
    assert all(v is None for v in offset_ious(masks & False, masks & False, 2).values())
    with pytest.raises(ValueError, match="4 predicted masks against 3"):
        offset_ious(masks, masks[:3], 1)


def test_truth_check_tells_a_missed_click_on_tissue_from_one_on_the_tool(tmp_path):
    """analysis/truth_check.py: of two clicked jaws, the chain found the one on the tool; the
    other click lies on the tissue (a jaw the video does not show), in frames 0-2, and on the
    tool's shaft in frame 3."""
    from endo_drake.analysis.truth_check import missed_jaw_clicks, unseen_jaw_sheet
    root = _video_set(tmp_path / "set", frames=4)
    frames, records = {}, []
    for k in range(4):
        tip = (40 + 4 * k, 30 + 2 * k)
        # frame 3: on the shaft, which runs from (0, 20) to the tip
        on_shaft = (20, round(20 + (tip[1] - 20) * 20 / tip[0]))
        other = (tip[0] + 2, tip[1] - 14) if k < 3 else on_shaft
        frames[f"{k:04d}"] = [{"side": "left", "tips": [list(tip), list(other)]}]
        records.append({"index": k, "source": f"video.avi:{k}",
                        "instruments": [{"side": "left", "tips": [list(tip)]}]})
    (root / "tips.json").write_text(json.dumps({"frames": frames}))
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "tips.json").write_text(json.dumps({"frames": records}))
    r = missed_jaw_clicks(root, tmp_path / "run" / "tips.json")
    assert r["left"]["pairs_one_found"] == 4 and r["left"]["missed_on_tissue_like_pixels"] == 3
    assert r["left"]["a_star_missed_median"] > r["left"]["a_star_found_median"] + 10
    sheet = cv2.imread(str(unseen_jaw_sheet(root, "left", [[0, 1], [2, 3]],
                                            tmp_path / "sheet.png", half_size=(20, 15))))
    # a title of 30 px, two rows of frames of 2 x 30 px of crop at zoom 2 and 4 px of gap
    assert sheet.shape[:2] == (30 + 2 * (2 * 2 * 30 + 4), 2 * (2 * 40 + 4))
    green = (sheet[..., 1] > 200) & (sheet[..., 0] < 80) & (sheet[..., 2] < 80)
    # frame 0's tile: no click drawn on the video above, its clicks below
    assert not green[30: 30 + 60, :84].any() and green[30 + 60: 30 + 120, :84].any()
    with pytest.raises(ValueError, match="no frames"):
        unseen_jaw_sheet(root, "left", [[0, 9]], tmp_path / "bad.png")


def test_closed_jaws_are_one_tip():
    assert merge_close_tips([(10, 10), (14, 10), (60, 10)], 20) == [(12.0, 10.0), (60.0, 10.0)]
    assert merge_close_tips([(10, 10), (40, 10)], 20) == [(10.0, 10.0), (40.0, 10.0)]


def _stripes(n: int = 24, size: int = 64, seed: int = 0):
    """Images with a dark bar on a bright varied background and its mask."""
    rng = np.random.default_rng(seed)
    X = np.empty((n, 3, size, size), np.uint8)
    Y = np.zeros((n, size, size), np.uint8)
    for i in range(n):
        img = rng.integers(120, 255, (size, size, 3), dtype=np.uint8)
        m = np.zeros((size, size), np.uint8)
        y0 = int(rng.integers(5, size - 15))
        cv2.line(m, (0, y0), (size - 1, int(rng.integers(5, size - 5))), 1, 6)
        img[m > 0] = rng.integers(0, 60, 3)
        X[i], Y[i] = img.transpose(2, 0, 1), m
    return X, Y


def test_the_bn_relu_recipe_keeps_every_channel_alive(tmp_path):
    """Conv-BN-ReLU trained from scratch: no ReLU channel of the model is silent on its
    training images. The paper's order, the shipped file: 3 of 8 first-layer channels never
    fire on real frames (seen on data, as its BatchNorm statistics say)."""
    X, Y = _stripes(48)  # 48 steps: the BatchNorm statistics have settled
    config = dataclasses.replace(COMPACT, levels=3, block="bn_relu", input_size=64)
    train(X, Y, tmp_path, config, TrainConfig(epochs=4, lr=1e-3, optimizer="adam"),
          progress=False)
    model = Segmenter.load(tmp_path / "best.pt").model
    assert model.config.block == "bn_relu"
    assert dead_relu_channels(model, torch.from_numpy(X)) == {}
    shipped = Segmenter.load().model
    if REALDATA_DIR.is_dir():
        real = find_pairs(REALDATA_DIR / "cholecseg8k-video01")
        images = torch.from_numpy(load_set(real[:8], 256)[0])
    else:
        images = torch.from_numpy(_stripes(8, 256)[0])
    # channels 0, 4 and 7 never fire; 3 nearly never (BN variance 4e-6, see models/README.md)
    assert {0, 4, 7} <= set(dead_relu_channels(shipped, images).get("down.0.1", []))
    # and a new model of the paper's order is a different architecture than the recipe's
    assert [type(m).__name__ for m in UNet(config).down[0]][:3] == ["Conv2d", "BatchNorm2d",
                                                                     "ReLU"]


def test_inference_folds_the_batchnorm_into_the_convolutions():
    """A bn_relu model runs with BatchNorm folded (no BatchNorm left in the blocks) and
    computes what the model does; a relu_bn one runs as it is."""
    torch.manual_seed(0)
    config = dataclasses.replace(COMPACT, levels=3, block="bn_relu", input_size=64)
    model = UNet(config)
    for m in model.modules():  # trained-like statistics, not the identity
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.2, 3.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.3, 0.3)
    seg = Segmenter(model)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in seg.network.down.modules())
    square = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    x = torch.from_numpy(square[..., ::-1].copy()).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        want = torch.softmax(model.eval()(x), dim=1)[0, 1].numpy()
    np.testing.assert_allclose(seg.probabilities_square(square), want, atol=1e-5)
    shipped = Segmenter.load()  # relu_bn: nothing to fold, every BatchNorm runs
    assert shipped.model.config.block == "relu_bn"
    n_bn = sum(isinstance(m, torch.nn.BatchNorm2d) for m in shipped.model.modules())
    assert n_bn >= 14 and sum(isinstance(m, torch.nn.BatchNorm2d)
                              for m in shipped.network.modules()) == n_bn


ENDOVIS = REALDATA_DIR / "endovis15-robotic"


def test_the_shipped_endovis_file_loads_and_segments_its_videos():
    """models/unet_endovis15.pt: the bn_relu compact U-Net, recording the frames it trained
    on; on frames of both videos (which it trained on: a check that the file is the trained
    one, the held-out figures are in models/README.md) tool IoU well above the default's."""
    path = MODELS_DIR / "unet_endovis15.pt"
    seg = Segmenter.load(path)
    assert seg.model.config.block == "bn_relu"
    data = torch.load(path, weights_only=True)
    assert {r["source"]: len(r["frames"]) for r in data["trained_on"]} == {
        "dataset1": 370, "dataset2": 375}
    if not ENDOVIS.is_dir():
        pytest.skip(f"{ENDOVIS} is absent")
    pairs = find_pairs(ENDOVIS)
    picks = [pairs[i] for i in np.linspace(0, len(pairs) - 1, 12).round().astype(int)]
    result = evaluate_folder(seg, picks, tips=False)
    assert result["pooled_iou"] > 0.8


def test_train_cli_takes_the_online_augmentations_ranges(tmp_path, capsys):
    """--zoom-share, --max-zoom, --max-rotation-deg and --no-photometric set the ranges of
    --augment, which the checkpoint records; without --augment they are an error."""
    _video_set(tmp_path / "other", frames=2)
    common = ["train", "--data", str(tmp_path / "other"), "--block", "bn_relu", "--levels", "3",
              "--epochs", "1"]
    assert main([*common, "--augment", "--zoom-share", "0.5", "--max-zoom", "2.5",
                 "--max-rotation-deg", "0", "--no-photometric", "--out",
                 str(tmp_path / "z")]) == 0
    aug = torch.load(tmp_path / "z" / "best.pt", weights_only=True)["augmentation"]
    assert aug["zoom_share"] == 0.5 and aug["max_zoom"] == 2.5 and aug["max_rotation"] == 0.0
    assert tuple(aug["brightness"]) == (1.0, 1.0) and aug["max_hue"] == 0.0
    assert main([*common, "--augment", "--out", str(tmp_path / "d")]) == 0
    default = torch.load(tmp_path / "d" / "best.pt", weights_only=True)["augmentation"]
    assert default["max_zoom"] == 1.6 and tuple(default["brightness"]) == (0.75, 1.3)
    capsys.readouterr()
    assert main([*common, "--max-zoom", "2", "--out", str(tmp_path / "e")]) == 2
    assert "--max-zoom set(s) the online augmentation: add --augment" in capsys.readouterr().err
    assert main([*common, "--augment", "--max-zoom", "0.5", "--out", str(tmp_path / "f")]) == 2
    assert "max_zoom must be >= 1" in capsys.readouterr().err
    # checked before any frame is read: a missing set is not what it reports
    assert main(["train", "--data", str(tmp_path / "missing"), "--zoom-share", "0.5", "--out",
                 str(tmp_path / "g")]) == 2
    assert "--zoom-share set(s) the online augmentation" in capsys.readouterr().err
