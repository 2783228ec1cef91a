"""The synthetic segmentation data set and the folder loader."""

import json

import cv2
import numpy as np
import pytest
import torch

from endo_drake.cli import main
from endo_drake.stations.dataset import augment, generate
from endo_drake.vision.content import segmentation_area
from endo_drake.vision.datasets import DatasetError, find_pairs, load_pair, load_pair_8bit
from endo_drake.vision.preprocess import content_crop
from endo_drake.vision.segmentation import Segmenter


@pytest.fixture(scope="module")
def small_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    manifest = generate(out, 6, seed=3, workers=1, progress=False)
    return out, manifest


def test_generation_writes_pairs_and_a_manifest(small_set):
    out, manifest = small_set
    assert manifest["frames"] == 6 and manifest["with_tools"] + manifest["without_tools"] == 6
    data = json.loads((out / "manifest.json").read_text())
    assert data["seed"] == 3 and data["raw_share"] == 0.15 and data["task_share"] == 0.25
    assert data["steel_shaft_share"] == 0.5 and data["near_share"] == 0.25
    assert data["defocus_share"] == 0.3
    assert "station" in data["scenario"]
    pairs = find_pairs(out)
    assert len(pairs) == 6
    img = cv2.imread(str(pairs[0].image))
    mask = cv2.imread(str(pairs[0].mask), cv2.IMREAD_GRAYSCALE)
    assert img.shape[:2] == mask.shape == (270, 480)
    assert set(np.unique(mask)) <= {0, 255}
    assert img[0, 0].sum() == 0  # black outside the content disc


def test_generation_is_deterministic_for_a_seed(small_set, tmp_path):
    out, _ = small_set
    generate(tmp_path, 3, seed=3, workers=1, progress=False)
    for name in ("000000", "000001", "000002"):
        for sub in ("images", "masks"):
            a = cv2.imread(str(out / sub / f"{name}.png"))
            b = cv2.imread(str(tmp_path / sub / f"{name}.png"))
            np.testing.assert_array_equal(a, b)
    other = tmp_path / "other"
    generate(other, 1, seed=4, workers=1, progress=False)
    assert not np.array_equal(cv2.imread(str(other / "images" / "000000.png")),
                              cv2.imread(str(out / "images" / "000000.png")))


def test_rendered_frames_are_lit_like_the_station_camera():
    """Before augmentation a frame is the station's camera image: black outside the disc,
    neither blank nor saturated inside (an 8-bit gain used as a factor once made it white)."""
    from endo_drake.scenario import load_scenario
    from endo_drake.stations.dataset import _station, render_frame

    scenario = load_scenario("default", overrides={"surgeon.enabled": False,
                                                   "station.render_cameras": True})
    station = _station(scenario, np.random.default_rng(0))
    context = station.CreateDefaultContext()
    inside = station.GetSubsystemByName("left_optics").inside
    tools = jaws = 0
    for i in range(3):
        image, mask = render_frame(station, context, np.random.default_rng([5, i]),
                                   scenario.endoscope.model(), scenario)
        assert image.shape[:2] == mask.shape == inside.shape
        assert image[~inside].max() == 0 and not mask[~inside].any()
        saturated = (image[inside] >= 250).all(axis=1).mean()
        assert saturated < 0.1 and 20 < image[inside].mean() < 180, (i, saturated)
        assert set(np.unique(mask)) <= {0, 1, 2}  # background, shaft, jaws
        tools += int(mask.any())
        jaws += int((mask == 2).any())
    assert tools > 0 and jaws > 0
    # With a depth of field (tools close to the lens), the same scene, blurred, still black
    # outside the disc, the same mask.
    for i in range(20):
        sharp, mask = render_frame(station, context, np.random.default_rng([5, i]),
                                   scenario.endoscope.model(), scenario, near_share=1.0)
        if (mask > 0).mean() > 0.04:
            break
    blurred, same = render_frame(station, context, np.random.default_rng([5, i]),
                                 scenario.endoscope.model(), scenario, near_share=1.0,
                                 blur_px=1.5)
    assert np.array_equal(same, mask) and blurred[~inside].max() == 0
    edges = [cv2.Laplacian(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), cv2.CV_32F)[mask > 0].var()
             for im in (sharp, blurred)]
    assert edges[1] < 0.7 * edges[0], edges


def test_the_scenario_colours_the_shafts_and_the_data_set_draws_steel_ones():
    """station.grasper_shaft_rgb is what the camera renders; half the chunks get light grey."""
    from endo_drake.scenario import ScenarioError, load_scenario
    from endo_drake.stations.dataset import _draw_chunk_look, render_frame
    from endo_drake.stations.sim import MakeSimStation

    shafts = {}
    for rgb in ([0.07, 0.07, 0.08], [0.7, 0.7, 0.72]):
        scenario = load_scenario("default", overrides={
            "surgeon.enabled": False, "station.render_cameras": True,
            "station.grasper_shaft_rgb": rgb})
        station = MakeSimStation(scenario)
        context = station.CreateDefaultContext()
        pixels = []
        for i in range(6):
            image, mask = render_frame(station, context, np.random.default_rng([3, i]),
                                       scenario.endoscope.model(), scenario)
            pixels.append(image[mask == 1])
        shafts[rgb[0]] = np.concatenate(pixels).mean()
    assert shafts[0.7] > shafts[0.07] + 40, shafts
    with pytest.raises(ScenarioError, match="grasper_shaft_rgb"):
        load_scenario("default", overrides={"station.grasper_shaft_rgb": [1.5, 0, 0]})
    station_config = load_scenario("default").station
    steel = []
    for chunk in range(40):
        _draw_chunk_look(station_config, np.random.default_rng([9, chunk]))
        steel.append(station_config.grasper_shaft_rgb[2] > 0.2)
    assert 0.3 < np.mean(steel) < 0.7
    for share in (0.0, 1.0):  # generate(steel_share=...) sets every chunk's shafts
        _draw_chunk_look(station_config, np.random.default_rng([9, 0]), share)
        assert (station_config.grasper_shaft_rgb[2] > 0.2) == bool(share)


def test_defocus_blurs_what_is_nearer_than_the_focus_and_keeps_the_rest():
    from endo_drake.stations.dataset import defocus

    img = (np.random.default_rng(0).random((60, 80, 3)) * 255).astype(np.uint8)
    depth = np.full((60, 80), np.inf, np.float32)
    assert np.array_equal(defocus(img, depth, 2.0), img)  # all far: sharp
    depth[:, :40] = 0.025  # the left half at 2.5 cm: sigma 2 px * (5 / 2.5 - 1)
    out = defocus(img, depth, 2.0)
    assert np.abs(out[:, :35].astype(int) - cv2.GaussianBlur(img, (0, 0), 2.0)[:, :35]).max() <= 1
    assert np.array_equal(out[:, 40:], img[:, 40:])
    with pytest.raises(ValueError, match="differ"):
        defocus(img, depth[:10], 2.0)


def test_tool_tips_cover_the_whole_view_out_to_its_rim():
    """Tips are drawn over the image's disc (zone C and the rim included), never behind it."""
    from endo_drake.stations.dataset import _tip_in_view

    half_fov = np.tan(np.deg2rad(120.0) / 2.0)
    tips = np.array([_tip_in_view(np.random.default_rng([7, i]), half_fov)
                     for i in range(2000)])
    r = np.hypot(tips[:, 0], tips[:, 1]) / tips[:, 2] / half_fov  # fraction of the radius
    assert (tips[:, 2] >= 0.018).all() and (tips[:, 2] <= 0.11).all()
    assert 0.11 < (tips[:, 2] < 0.03).mean() < 0.16  # near: 0.25 * 12 / 22 below 3 cm
    assert r.max() <= 1.0 and r.max() > 0.97
    assert 0.25 < (r > 0.6).mean() < 0.33  # zone C: outside 60 % of the radius
    angles = np.arctan2(tips[:, 1], tips[:, 0])  # all around the centre
    assert np.histogram(angles, bins=4, range=(-np.pi, np.pi))[0].min() > 400
    near = np.array([_tip_in_view(np.random.default_rng([7, i]), half_fov, near_share=1.0)
                     for i in range(200)])
    assert (near[:, 2] <= 0.04).all()  # generate(near_share=1): every tool close


def test_task_poses_put_the_tools_where_the_closed_loop_has_them():
    """render_frame(task_pose=True): both graspers at the station's hold poses or on the
    simulated surgeon's plan (jaw tips inside the trainer it is clipped to), with tool views in
    zone C among the frames; generate() checks its shares."""
    from endo_drake.scenario import load_scenario
    from endo_drake.stations.dataset import _station, render_frame
    from endo_drake.surgeon import TRAINER_INTERIOR

    scenario = load_scenario("default", overrides={"surgeon.enabled": False,
                                                   "station.render_cameras": True})
    station = _station(scenario, np.random.default_rng(0))
    context = station.CreateDefaultContext()
    plant = station.GetSubsystemByName("plant")
    pc = plant.GetMyContextFromRoot(context)
    h, w = station.GetSubsystemByName("left_optics").inside.shape
    yy, xx = np.mgrid[:h, :w]
    zone_c = np.hypot(xx - w / 2, yy - h / 2) > 0.6 * h / 2
    hold = surgeon = in_c = 0
    lo, hi = np.array(TRAINER_INTERIOR).T
    for i in range(9):
        _, mask = render_frame(station, context, np.random.default_rng([11, i]),
                               scenario.endoscope.model(), scenario, task_pose=True)
        q = {side: plant.GetPositions(pc, plant.GetModelInstanceByName(f"{side}_grasper"))
             for side in ("left", "right")}
        if all(np.allclose(q[s], getattr(scenario.station, f"{s}_grasper_q")) for s in q):
            hold += 1
        else:
            surgeon += 1
            for side in q:
                tip = plant.CalcPointsPositions(
                    pc, plant.GetFrameByName("tip_a", plant.GetModelInstanceByName(
                        f"{side}_grasper")), np.zeros(3), plant.world_frame()).ravel()
                assert (tip > lo - 0.01).all() and (tip < hi + 0.01).all(), (i, side, tip)
        in_c += int((mask > 0)[zone_c].any())
    assert hold > 0 and surgeon > 0 and in_c > 0, (hold, surgeon, in_c)
    with pytest.raises(ValueError, match="task_share"):
        generate("unused", 1, task_share=1.5)
    for name in ("steel_share", "near_share", "defocus_share"):
        with pytest.raises(ValueError, match=name):
            generate("unused", 1, **{name: -0.1})


def test_augment_tints_some_tools_with_the_background_colour():
    """Metal reflects the scene: on a red background a grey shaft comes out reddish in some
    frames (its red over blue beyond what the photometry's channel gains alone give)."""
    img = np.zeros((100, 160, 3), np.uint8)
    cv2.circle(img, (80, 50), 48, (25, 25, 150), -1)  # BGR: red tissue
    mask = np.zeros((100, 160), np.uint8)
    cv2.line(mask, (20, 50), (90, 50), 1, 14)
    img[mask > 0] = (128, 128, 128)
    ratios = []
    for i in range(60):
        out, m = augment(img, mask, np.random.default_rng(i), raw_share=0.0)
        tool = (m > 0) & (mask > 0)
        if tool.sum() > 100:
            b, _, r = out[tool].astype(float).mean(axis=0)
            ratios.append(r / max(b, 1.0))
    ratios = np.array(ratios)
    assert len(ratios) > 40 and 0.2 < (ratios > 1.4).mean() < 0.7, np.round(ratios, 2)


def test_augment_can_give_the_jaws_their_own_bright_metal():
    """A mask with jaws (2) comes back binary; in some frames the jaws are brighter than
    the dark shaft, as polished steel behind an insulated shaft."""
    img = np.zeros((100, 160, 3), np.uint8)
    cv2.circle(img, (80, 50), 48, (60, 70, 180), -1)
    mask = np.zeros((100, 160), np.uint8)
    cv2.line(mask, (30, 50), (70, 50), 1, 8)
    cv2.line(mask, (70, 50), (85, 50), 2, 8)
    img[mask > 0] = (40, 40, 40)
    brighter = 0
    for i in range(20):
        out, m = augment(img, mask, np.random.default_rng(i))
        assert set(np.unique(m)) <= {0, 1}
        jaws = (mask == 2) & (m > 0)
        shaft = (mask == 1) & (m > 0)
        if jaws.any() and shaft.any():
            brighter += int(out[jaws].mean() > out[shaft].mean() + 40)
    assert 4 <= brighter <= 18


def test_augment_leaves_some_frames_as_the_station_renders_them():
    """RAW_SHARE of the frames keep the closed loop's own look (its renders, unaugmented)."""
    from endo_drake.stations.dataset import RAW_SHARE

    img = np.zeros((60, 100, 3), np.uint8)
    cv2.circle(img, (50, 30), 28, (60, 70, 180), -1)
    mask = np.zeros((60, 100), np.uint8)
    cv2.line(mask, (20, 30), (50, 30), 2, 5)
    raw = sum(np.array_equal(augment(img, mask, np.random.default_rng(i))[0], img)
              for i in range(200))
    assert abs(raw / 200 - RAW_SHARE) < 0.07
    out, m = augment(img, mask, np.random.default_rng(0), raw_share=1.0)
    np.testing.assert_array_equal(out, img)
    np.testing.assert_array_equal(m, (mask > 0).astype(np.uint8))
    with pytest.raises(ValueError, match="raw_share"):
        generate("unused", 1, raw_share=1.5)


def test_tissue_texture_is_a_bgr_image_in_range():
    from endo_drake.stations.dataset import tissue_texture

    a = tissue_texture((60, 100), np.random.default_rng(1))
    b = tissue_texture((60, 100), np.random.default_rng(1))
    assert a.shape == (60, 100, 3) and a.dtype == np.float32
    assert 0.0 <= a.min() and a.max() <= 1.0 and a.std() > 0.01
    np.testing.assert_array_equal(a, b)
    assert (a[..., 2] >= a[..., 0]).mean() > 0.8  # reds and pinks: more red than blue


def test_augment_keeps_the_surround_black_and_the_mask_binary():
    rng = np.random.default_rng(0)
    img = np.zeros((100, 160, 3), np.uint8)
    cv2.circle(img, (80, 50), 48, (60, 70, 180), -1)
    mask = np.zeros((100, 160), np.uint8)
    cv2.line(mask, (0, 50), (80, 50), 1, 8)
    mask &= (img.max(axis=2) > 0).astype(np.uint8)
    out, m = augment(img, mask, rng)
    assert out.shape == img.shape and out[0, 0].sum() == 0
    assert set(np.unique(m)) <= {0, 1} and m.sum() <= mask.sum()


def test_loader_errors_name_the_problem(tmp_path):
    with pytest.raises(DatasetError, match="no image/mask pairs"):
        find_pairs(tmp_path)
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), np.zeros((20, 30, 3), np.uint8))
    with pytest.raises(DatasetError, match="have no mask"):
        find_pairs(tmp_path)
    cv2.imwrite(str(tmp_path / "masks" / "a.png"), np.zeros((10, 30), np.uint8))
    (pair,) = find_pairs(tmp_path)
    with pytest.raises(DatasetError, match="differ"):
        load_pair(pair)


def test_training_masks_lie_on_the_image_they_label(tmp_path):
    """The loader's 256 mask, mapped back to the frame, has the frame mask's centroid and
    shape: sampling each crop pixel's corner (INTER_NEAREST) shifted the labels by 0.74 px."""
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    img = np.zeros((270, 480, 3), np.uint8)
    cv2.circle(img, (240, 135), 150, (60, 70, 180), -1)
    mask = np.zeros((270, 480), np.uint8)
    cv2.line(mask, (150, 60), (330, 200), 255, 9)
    cv2.ellipse(mask, (260, 110), (30, 12), 20, 0, 360, 255, -1)
    cv2.imwrite(str(tmp_path / "images" / "a.png"), img)
    cv2.imwrite(str(tmp_path / "masks" / "a.png"), mask)
    (pair,) = find_pairs(tmp_path)
    _, small = load_pair_8bit(pair)
    _, crop = content_crop(img, segmentation_area(img), 256)
    ys, xs = np.nonzero(small)
    cx, cy = crop.to_full((xs.mean(), ys.mean()))
    Y, X = np.nonzero(mask)
    assert abs(cx - X.mean()) < 0.15 and abs(cy - Y.mean()) < 0.15
    # Back to the frame (as the segmenter resizes its output) it covers the same pixels.
    frame = crop.to_frame(small, mask.shape) > 0.5
    truth = mask > 0
    assert (frame & truth).sum() / (frame | truth).sum() > 0.95
    # As coverage (soft training targets) the edges lie between 0 and 255, and the 0/1 mask
    # is where at least half of a pixel is tool.
    _, share = load_pair_8bit(pair, coverage=True)
    assert ((share > 0) & (share < 255)).sum() > 100
    np.testing.assert_array_equal(share >= 128, small.astype(bool))


def test_train_and_evaluate_cli(small_set, tmp_path, capsys):
    out, _ = small_set
    run = tmp_path / "run"
    assert main(["train", "--data", str(out), "--val", str(out), "--epochs", "1",
                 "--out", str(run)]) == 0
    assert (run / "best.pt").is_file() and (run / "loss.png").is_file()
    assert main(["evaluate", "segmentation", "--data", str(out), "--weights",
                 str(run / "best.pt"), "--json", str(tmp_path / "e.json")]) == 0
    data = json.loads((tmp_path / "e.json").read_text())
    assert data["frames"] == 6 and len(data["per_frame"]) == 6
    assert "mean tool IoU" in capsys.readouterr().out
    # --levels, --context and --bottleneck-blocks change the config; a bad --context is
    # refused by name
    assert main(["train", "--data", str(out), "--epochs", "1", "--levels", "3", "--context",
                 "1,2", "--bottleneck-blocks", "1", "--out", str(tmp_path / "ctx")]) == 0
    config = Segmenter.load(tmp_path / "ctx" / "best.pt").model.config
    assert config.levels == 3 and config.context_bins == (1, 2) and config.bottleneck_blocks == 1
    with pytest.raises(SystemExit):
        main(["train", "--data", str(out), "--context", "1,x", "--out", str(tmp_path / "b")])
    assert "--context: expected 'none' or integers" in capsys.readouterr().err
    # --input-size and --full-res-convs: a file of another size and with two full-resolution
    # convolutions starts one at 96 px with one; the segmenter then works at 96 px
    assert main(["train", "--data", str(out), "--epochs", "1", "--init", str(run / "best.pt"),
                 "--input-size", "96", "--full-res-convs", "1", "--out",
                 str(tmp_path / "big")]) == 0
    seg = Segmenter.load(tmp_path / "big" / "best.pt")
    assert seg.model.config.input_size == 96 and seg.model.config.full_res_convs == 1
    assert seg.probabilities_square(np.zeros((50, 50, 3), np.uint8)).shape == (96, 96)
    with pytest.raises(SystemExit):  # out of 32..1024 px
        main(["train", "--data", str(out), "--input-size", "0", "--out", str(tmp_path / "z")])
    capsys.readouterr()
    assert main(["train", "--data", str(out), "--input-size", "100", "--out",  # 2^(4-1) = 8
                 str(tmp_path / "z")]) == 2
    assert "input_size must be a multiple of 8" in capsys.readouterr().err
    # the small parts' weight is recorded with the loss; without the cross-entropy it is
    # refused by name
    assert main(["train", "--data", str(out), "--epochs", "1", "--ce-weight", "1",
                 "--small-part-weight", "20", "--surfaces", "0.5", "--out",
                 str(tmp_path / "sp")]) == 0
    checkpoint = torch.load(tmp_path / "sp" / "best.pt", weights_only=True)
    assert checkpoint["loss"] == {"ce_weight": 1.0, "small_part_weight": 20.0,
                                  "small_part_fraction": 0.005}
    assert checkpoint["painted"] == {"surfaces": 0.5, "distractors": 0.0, "tool_recolour": 0.0}
    capsys.readouterr()
    assert main(["train", "--data", str(out), "--small-part-weight", "20", "--out",
                 str(tmp_path / "sp2")]) == 2
    assert "needs ce_weight" in capsys.readouterr().err
    for flag, value, said in (("--small-part-weight", "0.5", "must be >= 1"),
                              ("--small-part-fraction", "2", "in (0, 1)")):
        assert main(["train", "--data", str(out), "--ce-weight", "1", flag, value, "--out",
                     str(tmp_path / "sp3")]) == 2
        assert said in capsys.readouterr().err
