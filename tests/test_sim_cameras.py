"""The simulated station's cameras: ports, endoscopic look, ground-truth tips vs labels."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from endo_drake.scenario import load_scenario
from endo_drake.stations.grasper import grasper_q
from endo_drake.stations.sim import MakeSimStation, body_labels, fix_inputs


@pytest.fixture(scope="module")
def station():
    return MakeSimStation(load_scenario("default"))


def context(station):
    ctx = station.CreateDefaultContext()
    fix_inputs(station, ctx)
    return ctx


def render(station, ctx, side="left"):
    """Render now (the station's cameras sample at their rate; evaluate the sensor itself)."""
    cam = station.GetSubsystemByName(f"{side}_camera")
    sensor = cam.sensor()
    cam_ctx = cam.GetMyContextFromRoot(ctx)
    sensor_ctx = cam.GetSubsystemContext(sensor, cam_ctx)
    optics = station.GetSubsystemByName(f"{side}_optics")
    color = sensor.color_image_output_port().Eval(sensor_ctx)
    label = sensor.label_image_output_port().Eval(sensor_ctx)
    o_ctx = optics.CreateDefaultContext()
    optics.get_input_port(0).FixValue(o_ctx, color)
    optics.get_input_port(1).FixValue(o_ctx, label)
    return (optics.GetOutputPort("image").Eval(o_ctx).data,
            optics.GetOutputPort("label_image").Eval(o_ctx).data[..., 0])


def test_image_ports_and_sizes(station):
    ctx = context(station)
    Simulator(station, ctx).AdvanceTo(0.15)
    img = station.GetOutputPort("left_image").Eval(ctx)
    assert (img.width(), img.height()) == (480, 270)
    for name in ("right_image", "left_label_image", "right_label_image", "depth_image"):
        port = station.GetOutputPort(name).Eval(ctx)
        assert (port.width(), port.height()) == (480, 270)
    assert station.GetOutputPort("image_time").Eval(ctx)[0] == pytest.approx(0.1)
    assert len(station.GetOutputPort("true_tips").Eval(ctx)) == 4


def test_colour_only_cameras_render_the_same_images(station):
    """render_truth_images off (the closed loop's setting): no label or depth port, and the
    colour images are the ones the full cameras give (they render only the square around the
    content disc: a few of its pixels on edges in the scene differ in their anti-aliasing)."""
    light = MakeSimStation(load_scenario("default",
                                         overrides={"station.render_truth_images": False}))
    names = {light.get_output_port(i).get_name() for i in range(light.num_output_ports())}
    assert {"left_image", "right_image", "image_time"} <= names
    assert not names & {"left_label_image", "right_label_image", "depth_image"}
    images = []
    for s in (station, light):
        ctx = context(s)
        Simulator(s, ctx).AdvanceTo(0.15)
        images.append([np.asarray(s.GetOutputPort(f"{side}_image").Eval(ctx).data).copy()
                       for side in ("left", "right")])
        assert s.GetOutputPort("image_time").Eval(ctx)[0] == pytest.approx(0.1)
    for full, colour_only in zip(images[0], images[1], strict=True):
        assert full[..., :3].max() > 50 and full.shape == colour_only.shape
        differ = np.abs(full.astype(int) - colour_only).max(axis=2) > 0
        assert differ.sum() <= 1e-3 * differ.size, differ.sum()
        np.testing.assert_array_equal(colour_only[:, :105], 0 * colour_only[:, :105] + [0, 0, 0,
                                                                                      255])


def test_endoscopic_look_and_both_tools_in_view(station):
    ctx = context(station)
    img, label = render(station, ctx)
    assert np.all(img[0, 0, :3] == 0) and np.all(img[-1, -1, :3] == 0)  # black surround
    centre = img[135, 240, :3].astype(int).sum()
    rim = img[135, 110, :3].astype(int).sum()
    assert centre > 0
    names = body_labels(station.GetSubsystemByName("plant"))
    seen = {names.get(int(v), "") for v in np.unique(label)}
    assert {"left_grasper/shaft", "right_grasper/shaft"} <= seen
    tips = station.GetOutputPort("true_tips").Eval(ctx)
    assert all(t.visible for t in tips)
    del rim


def test_the_floor_shows_its_tissue_coloured_tiles(station):
    """The floor is one textured mesh (sdf/trainer_floor.*): its pixels are reds and pinks
    that vary from tile to tile (a texture that failed to load renders one flat colour)."""
    ctx = context(station)
    img, label = render(station, ctx)
    names = body_labels(station.GetSubsystemByName("plant"))
    trainer = [v for v, n in names.items() if n == "lastt_trainer/box"]
    rgb = img[..., :3].astype(int)
    floor = np.isin(label, trainer) & (rgb[..., 0] > rgb[..., 2] + 30)  # the red tiles
    assert floor.sum() > 2000, floor.sum()
    tiles = rgb[floor]
    assert (tiles[:, 0] > tiles[:, 1]).mean() > 0.9  # red over green: tissue, not white or grey
    hue = tiles[:, 2] / tiles[:, 0]  # blue against red differs from tile to tile
    assert np.percentile(hue, 90) - np.percentile(hue, 10) > 0.1


def test_true_tip_pixels_are_labelled_as_their_jaw(station):
    rng = np.random.default_rng(4)
    plant = station.GetSubsystemByName("plant")
    names = body_labels(plant)
    checked = 0
    for _ in range(8):
        ctx = context(station)
        pc = plant.GetMyContextFromRoot(ctx)
        camera = plant.GetFrameByName("camera")
        for side, sign in (("left", -1), ("right", 1)):
            g = plant.GetModelInstanceByName(f"{side}_grasper")
            X_GC = plant.CalcRelativeTransform(pc, plant.GetFrameByName("trocar", g), camera)
            s = np.array([sign * rng.uniform(0.008, 0.02), rng.uniform(-0.012, 0.012),
                          rng.uniform(0.06, 0.09)])
            plant.SetPositions(pc, g, grasper_q(X_GC @ s, opening=rng.uniform(0.0, 0.8),
                                                roll=rng.uniform(-1, 1)))
        _, label = render(station, ctx)
        for tip in station.GetOutputPort("true_tips").Eval(ctx):
            if not tip.visible:
                continue
            x, y = int(round(tip.pixel[0])), int(round(tip.pixel[1]))
            patch = label[max(0, y - 1):y + 2, max(0, x - 1):x + 2]
            jaw = f"{tip.side}_grasper/jaw_{tip.jaw}"
            assert jaw in {names.get(int(v), "") for v in np.unique(patch)}, (tip, jaw)
            checked += 1
    assert checked >= 24
