"""Tooltip localization on synthetic masks with known tips: the cases of the paper's Fig. 5,
edge cases, resolutions, and a property test on random masks."""

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from endo_drake.vision.content import border_distance, content_from_circle, find_content_area
from endo_drake.vision.metrics import evaluate_frames, match_frame
from endo_drake.vision.skeleton_graph import build_graph, skeletonize_mask
from endo_drake.vision.synthetic import SyntheticTool, draw_tool, random_scene
from endo_drake.vision.tooltips import LocalizerParams, localize, localize_detailed


def scene(size=256, circle=True):
    mask = np.zeros((size, size), np.uint8)
    content = (content_from_circle((size, size), size / 2, size / 2, 0.48 * size).mask
               if circle else np.ones((size, size), bool))
    return mask, content


def tool(mask, side, entry, wrist, opening=0.8, shaft=0.07, jaw=0.1, s=256):
    return draw_tool(mask, side, entry, wrist, shaft * s, jaw * s, 0.45 * shaft * s, opening)


def assert_found(instruments, tools, shape, tol_fraction=0.025):
    pred = [t for i in instruments for t in i.tips]
    truth = [t for tl in tools for t in tl.tips]
    pairs = match_frame(pred, truth, shape, "distance", tol_fraction)
    assert len(pairs) == len(truth) == len(pred), (pred, truth)
    for inst in instruments:
        same = [tl for tl in tools if tl.side == inst.side]
        assert len(same) == 1, f"side {inst.side} of {inst} not among {[t.side for t in tools]}"
        assert len(match_frame(inst.tips, list(same[0].tips), shape, "distance",
                               tol_fraction)) == len(same[0].tips)


# -- the graph ---------------------------------------------------------------------------------

def test_graph_of_a_fork_has_three_ends_and_a_junction():
    mask = np.zeros((100, 100), np.uint8)
    cv2.line(mask, (5, 50), (50, 50), 1, 3)
    cv2.line(mask, (50, 50), (90, 20), 1, 3)
    cv2.line(mask, (50, 50), (90, 80), 1, 3)
    g = build_graph(skeletonize_mask(mask))
    degrees = sorted(g.degree(n) for n in g.pos)
    assert degrees == [1, 1, 1, 3]
    assert abs(sum(e.length for e in g.edges.values()) - (45 + 2 * 50)) < 15


def test_graph_of_a_ring_is_one_self_loop():
    mask = np.zeros((60, 60), np.uint8)
    cv2.circle(mask, (30, 30), 20, 1, 3)
    g = build_graph(skeletonize_mask(mask))
    assert len(g.pos) == 1 and len(g.edges) == 1
    (e,) = g.edges.values()
    assert e.u == e.v and 100 < e.length < 140


# -- the paper's cases --------------------------------------------------------------------------

def test_chain_closed_jaws_one_tip():
    mask, content = scene()
    t = tool(mask, "right", (250, 140), (150, 120), opening=0.0)
    inst = localize(mask & content, content)
    assert len(inst) == 1 and inst[0].side == "right" and len(inst[0].tips) == 1
    assert_found(inst, [t], mask.shape)


def test_bifurcation_open_jaws_two_tips():
    mask, content = scene()
    t = tool(mask, "left", (6, 120), (110, 130), opening=0.9)
    inst = localize(mask & content, content)
    assert_found(inst, [t], mask.shape)
    assert inst[0].entry[0] < 40  # entry on the left border


def test_two_tools_left_and_right():
    mask, content = scene()
    a = tool(mask, "left", (8, 150), (95, 120), opening=0.8)
    b = tool(mask, "right", (248, 110), (165, 140), opening=0.0)
    inst = localize(mask & content, content)
    assert [i.side for i in inst] == ["left", "right"]
    assert_found(inst, [a, b], mask.shape)


def test_hidden_leaf_with_three_neighbours_tip_on_the_other_shaft():
    """The left tool's closed tip rests on the right tool's shaft (a T in the skeleton)."""
    mask, content = scene()
    b = tool(mask, "right", (250, 100), (110, 160), opening=0.0, shaft=0.06)
    # Left tool: ends on b's shaft, below its axis.
    a = tool(mask, "left", (10, 60), (140, 128), opening=0.0, jaw=0.06)
    res = localize_detailed(mask & content, content)
    # The true tip is hidden under b's shaft; the junction is the best the mask shows.
    assert_found(res.instruments, [a, b], mask.shape, tol_fraction=0.05)


def test_hidden_leaf_with_two_neighbours_tips_touching():
    mask, content = scene()
    a = tool(mask, "left", (8, 180), (110, 126), opening=0.0, jaw=0.05)
    b = tool(mask, "right", (248, 180), (140, 126), opening=0.0, jaw=0.05)
    res = localize_detailed(mask & content, content)
    assert res.hidden_leaves
    assert [i.side for i in res.instruments] == ["left", "right"]
    meeting = 0.5 * (np.array(a.tips[0]) + np.array(b.tips[0]))
    assert np.linalg.norm(np.subtract(a.tips[0], b.tips[0])) < 6  # the tips touch
    for inst in res.instruments:
        assert len(inst.tips) == 1
        assert np.linalg.norm(np.subtract(inst.tips[0], meeting)) < 0.025 * 256


@pytest.mark.parametrize("blob", [5, 7, 9])
@pytest.mark.parametrize("right_tip", [(152, 150), (156, 160)])
def test_tools_joined_by_a_bent_piece_each_end_at_their_own_corner(blob, right_tip):
    """The simulated loop, seed 26 at 44 s: the right tool's pale end over the white board and
    a false blob from it up to the left tool's end, 7 cm behind it, make one skeleton path
    from entry to entry, a bridge. Cut at its narrowest stretch, both tools got the same tip,
    on the left tool (the right one read 3.5 cm too far). Each shaft leaves its own line at
    its end: each tool ends at its own corner, and the bent piece between them is left out."""
    mask, content = scene()
    ends = [(140, 128), right_tip]
    for entry, end, width in (((10, 188), ends[0], 10), ((246, 190), ends[1], 14)):
        cv2.line(mask, entry, end, 1, width)
    cv2.line(mask, right_tip, (140, 128), 1, blob)  # the bent piece (not along either shaft)
    # with the rule; without it; with the piece between the corners required to be longer
    for params, found in ((LocalizerParams(), True),
                          (LocalizerParams(bridge_departure_half_widths=math.inf), False),
                          (LocalizerParams(bridge_piece_half_widths=100.0), False)):
        res = localize_detailed(mask & content, content, params=params)
        assert [i.side for i in res.instruments] == ["left", "right"]
        right = all(len(i.tips) == 1 and np.linalg.norm(np.subtract(i.tips[0], end))
                    < 0.025 * 256 for i, end in zip(res.instruments, ends, strict=True))
        assert right == found, (params, res.instruments, ends)


def test_the_loop_frame_where_a_blob_joined_the_tools_gets_two_tips():
    """The closed loop's own case (seed 26, 44.67 s, `compact5_loop/best.pt`): the mask the
    segmenter gave at 256 px (tests/data, with the square's content area) and the truth
    projected into it. Cut at the narrowest stretch, both tools got the far left tool's
    end; with the corner rule the right tool ends at its own end."""
    data = Path(__file__).parent / "data"
    mask = cv2.imread(str(data / "loop_seed26_44.67s_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    content = cv2.imread(str(data / "loop_seed26_44.67s_content.png"),
                         cv2.IMREAD_GRAYSCALE) > 0
    truth = {"left": (144.7, 133.5), "right": (150.9, 145.4)}  # square px, the jaws' tips
    on = localize_detailed(mask, content)
    off = localize_detailed(mask, content,
                            params=LocalizerParams(bridge_departure_half_widths=math.inf))
    for res, found in ((on, True), (off, False)):
        assert [i.side for i in res.instruments] == ["left", "right"]
        right = res.instruments[1].tips[0]
        assert (np.linalg.norm(np.subtract(right, truth["right"])) < 0.025 * 256) == found
    left, right = on.instruments[0].tips[0], on.instruments[1].tips[0]
    assert np.linalg.norm(np.subtract(left, right)) > 0.025 * 256  # two tips, not one
    assert np.linalg.norm(np.subtract(left, truth["left"])) < 0.04 * 256


def test_collinear_tools_meeting_tip_to_tip_are_still_cut_at_the_jaws():
    """Shafts on one line (the paper's pin passing) never leave it: the narrowest stretch
    (the jaws) cuts the bridge, as before the corner rule."""
    mask, content = scene()
    cv2.line(mask, (8, 128), (118, 128), 1, 14)
    cv2.line(mask, (248, 128), (138, 128), 1, 14)
    cv2.line(mask, (110, 128), (146, 128), 1, 5)  # the jaws, thin, meeting at x = 128
    res = localize_detailed(mask & content, content)
    assert [i.side for i in res.instruments] == ["left", "right"]
    for i in res.instruments:
        assert len(i.tips) == 1 and abs(i.tips[0][0] - 128) < 0.025 * 256, res.instruments


@pytest.mark.parametrize("angle_deg", [45, 60, 90, 120])
def test_straight_tools_meeting_at_an_angle_keep_their_touching_tips(angle_deg):
    """Two straight shafts whose tips touch at an angle (a V): both lines turn at one point,
    no piece lies between, and both tips stay where they touch, as without the corner rule
    (a narrower V, 30 degrees, merges the shafts into one region before they meet: not a
    bridge)."""
    mask, content = scene()
    meet = np.array([128.0, 120.0])
    for sign in (-1, 1):
        a = math.radians(90 + sign * angle_deg / 2)
        entry = meet + 200 * np.array([math.cos(a), math.sin(a)])
        cv2.line(mask, tuple(int(v) for v in entry), tuple(int(v) for v in meet), 1, 12)
    res = localize_detailed(mask & content, content)
    off = localize_detailed(mask & content, content,
                            params=LocalizerParams(bridge_departure_half_widths=math.inf))
    assert [i.side for i in res.instruments] == ["left", "right"]
    assert [i.tips for i in res.instruments] == [i.tips for i in off.instruments]
    for i in res.instruments:
        assert len(i.tips) == 1 and np.linalg.norm(np.subtract(i.tips[0], meet)) < 0.04 * 256, \
            res.instruments


def test_bridge_corner_parameters_are_checked():
    for name, bads in (("bridge_departure_half_widths", (0.0, -1.0, math.nan)),
                       ("bridge_piece_half_widths", (0.0, -1.0, math.nan)),
                       ("bridge_corner_reach_half_widths", (-1.0, math.nan, math.inf))):
        for bad in bads:
            with pytest.raises(ValueError, match=name):
                LocalizerParams(**{name: bad})
    LocalizerParams(bridge_departure_half_widths=math.inf, bridge_corner_reach_half_widths=0)


@pytest.mark.parametrize("seed", range(4))
def test_pinholes_in_a_shaft_do_not_break_tools_meeting_tip_to_tip(seed):
    """EndoVis'15 dataset1: glints left out of the silver instrument's mask make small cycles
    in its skeleton, and with the tools touching at the jaws each tool's tip landed on the
    other's shaft. Holes smaller than a speck are filled first."""
    rng = np.random.default_rng(seed)
    mask, content = scene()
    a = tool(mask, "left", (8, 180), (110, 126), opening=0.0, jaw=0.05)
    b = tool(mask, "right", (248, 180), (140, 126), opening=0.0, jaw=0.05)
    for _ in range(6):  # 2-px glints inside the left shaft
        s = rng.uniform(0.3, 0.9)
        x, y = int(8 + s * 102), int(180 - s * 54 + rng.uniform(-2, 2))
        mask[y, x : x + 2] = 0
    meeting = 0.5 * (np.array(a.tips[0]) + np.array(b.tips[0]))
    for specks, found in ((1.0, True), (0.0, False)):  # with the rule, and without it
        res = localize_detailed(mask & content, content,
                                params=LocalizerParams(max_pinhole_specks=specks))
        right = [i.side for i in res.instruments] == ["left", "right"] and all(
            len(i.tips) == 1 and np.linalg.norm(np.subtract(i.tips[0], meeting)) < 0.025 * 256
            for i in res.instruments)
        assert right == found, (specks, res.instruments)


def test_pinhole_parameter_is_checked():
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="max_pinhole_specks"):
            LocalizerParams(max_pinhole_specks=bad)


def test_a_pocket_of_a_ragged_edge_is_not_a_pinhole():
    """A hole that touches the outside at a corner is a notch of the mask's ragged edge, not
    a glint: not filled (noise that closes the crotch between open jaws must not shorten
    them; test_ragged_border_of_the_mask)."""
    mask, content = scene()
    cv2.line(mask, (0, 128), (200, 128), 1, 14)  # rows 121-135
    mask[120, 101] = 1  # a pixel of noise above the upper edge ...
    mask[121, 101] = 0  # ... closes a notch below it, open to the outside at its corners
    mask[128, 150:152] = 0  # a 2-px glint in the middle
    from endo_drake.vision.tooltips import _Pipeline
    pipe = _Pipeline(mask.astype(bool) & content, content, 2, 2)
    pipe.fill_pinholes()
    assert not pipe.mask[121, 101] and pipe.mask[128, 150:152].all()


def test_four_neighbour_overlap_crossing_shafts():
    mask, content = scene()
    a = tool(mask, "left", (10, 200), (190, 70), opening=0.0, shaft=0.05, jaw=0.06)
    b = tool(mask, "right", (246, 200), (66, 70), opening=0.0, shaft=0.05, jaw=0.06)
    inst = localize(mask & content, content)
    assert [i.side for i in inst] == ["left", "right"]
    assert_found(inst, [a, b], mask.shape, tol_fraction=0.04)


# -- edge cases ----------------------------------------------------------------------------------

def test_no_tool():
    mask, content = scene()
    assert localize(mask, content) == []
    assert localize(np.zeros((0 + 5, 7), np.uint8)) == []


def test_islands_that_do_not_touch_the_border_are_ignored():
    mask, content = scene()
    t = tool(mask, "right", (250, 128), (150, 128), opening=0.0)
    cv2.circle(mask, (70, 70), 12, 1, -1)  # a false-positive blob in the middle
    inst = localize(mask & content, content)
    assert_found(inst, [t], mask.shape)


def test_ragged_border_of_the_mask():
    rng = np.random.default_rng(3)
    mask, content = scene()
    t = tool(mask, "left", (6, 128), (120, 110), opening=0.8)
    noise = rng.random(mask.shape) < 0.15
    edge = cv2.morphologyEx(mask, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)).astype(bool)
    mask[edge & noise] ^= 1
    inst = localize(mask & content, content)
    assert_found(inst, [t], mask.shape)


@pytest.mark.parametrize("size", [128, 256, 495, 1080])
def test_other_resolutions(size):
    k = size / 256
    mask, content = scene(size)
    t = tool(mask, "left", (6 * k, 150 * k), (120 * k, 110 * k), opening=0.8, s=size)
    u = tool(mask, "right", (250 * k, 120 * k), (160 * k, 150 * k), opening=0.0, s=size)
    inst = localize(mask & content, content)
    assert_found(inst, [t, u], mask.shape)


def test_tool_entering_at_the_frame_edge_of_a_cut_circle():
    mask = np.zeros((360, 640), np.uint8)
    content = content_from_circle((360, 640), 320, 180, 285).mask  # cut at top and bottom
    t = tool(mask, "right", (420, 0), (380, 150), opening=0.9, s=360)
    inst = localize(mask & content, content)
    assert_found(inst, [t], mask.shape)
    assert inst[0].entry[1] < 0.1 * 360  # enters through the top edge


def test_loop_skeleton_full_mask_and_tip_on_the_border_do_not_raise():
    mask, content = scene()
    cv2.circle(mask, (128, 128), 80, 1, 20)
    cv2.line(mask, (0, 128), (60, 128), 1, 15)  # the ring is attached to the border
    assert isinstance(localize(mask & content, content), list)
    full = content.astype(np.uint8)
    assert isinstance(localize(full, content), list)
    across = np.zeros((256, 256), np.uint8)
    cv2.line(across, (0, 128), (255, 128), 1, 20)  # border to border: two tools meeting
    inst = localize(across)
    assert [i.side for i in inst] == ["left", "right"]
    for i in inst:
        assert len(i.tips) == 1 and abs(i.tips[0][0] - 128) < 10


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="2D"):
        localize(np.zeros(10))
    with pytest.raises(ValueError, match="content shape"):
        localize(np.zeros((10, 10)), np.ones((5, 5), bool))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), h=st.integers(16, 160), w=st.integers(16, 160),
       density=st.floats(0.0, 0.8), blobs=st.integers(0, 6))
def test_random_masks_never_raise_and_tips_lie_in_the_content(seed, h, w, density, blobs):
    rng = np.random.default_rng(seed)
    mask = (rng.random((h, w)) < density * 0.1).astype(np.uint8)
    for _ in range(blobs):
        p = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        q = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.line(mask, p, q, 1, int(rng.integers(1, 12)))
    content = content_from_circle((h, w), w / 2, h / 2, rng.uniform(0.3, 0.8) * max(h, w)).mask
    inst = localize(mask, content)
    assert len(inst) <= 2
    for i in inst:
        assert i.side in ("left", "right") and 1 <= len(i.tips) <= 2
        for x, y in i.tips:
            assert 0 <= x <= w - 1 and 0 <= y <= h - 1
            assert content[int(round(y)), int(round(x))]


# -- synthetic evaluation -----------------------------------------------------------------------

def test_synthetic_benchmark_meets_the_targets():
    rng = np.random.default_rng(2024)
    frames = []
    for i in range(200):
        sc = random_scene(rng, crossing=(i % 5 == 4))
        frames.append((localize(sc.mask, sc.content), sc.tools, sc.mask.shape))
    counts = evaluate_frames(frames, "iou")
    assert counts.precision >= 0.95
    assert counts.recall >= 0.9
    assert counts.frames_correct >= 0.97
    assert counts.side_accuracy >= 0.97
    dist = evaluate_frames(frames, "distance")
    assert dist.precision >= 0.95 and dist.recall >= 0.9


def test_content_area_of_a_synthetic_frame():
    img = np.zeros((360, 640, 3), np.uint8)
    cv2.circle(img, (320, 185), 280, (120, 90, 200), -1)
    cv2.circle(img, (200, 300), 40, (5, 5, 5), -1)  # dark tissue near the rim
    c = find_content_area(img)
    assert c.circle is not None and c.cut_by_frame
    cx, cy, r = c.circle
    assert abs(cx - 320) < 3 and abs(cy - 185) < 3 and abs(r - 280) < 3
    assert not find_content_area(np.full((50, 80), 200, np.uint8)).mask.size == 0
    assert find_content_area(np.full((50, 80), 200, np.uint8)).mask.all()


def test_synthetic_tool_tips_are_at_the_jaw_ends():
    mask = np.zeros((256, 256), np.uint8)
    t = draw_tool(mask, "left", (0, 128), (100, 128), 16, 30, 6, 0.0)
    assert isinstance(t, SyntheticTool) and len(t.tips) == 1
    x, y = t.tips[0]
    assert abs(x - (100 + 30 + 0.8 * 6)) < 1e-9 and abs(y - 128) < 1e-9
    assert mask[128, int(x) - 2] and not mask[128, int(x) + 3]


# -- real-mask shapes (found on the CholecSeg8k frames) ----------------------------------------

def test_jaws_that_meet_at_the_front_give_both_tips():
    """Open jaws whose tips touch in the mask (CholecSeg8k frames 0 and 7): a hole between
    them and a leaf only on the jaw that reaches beyond; the other jaw's tip is where the
    hole ends."""
    mask, content = scene()
    cv2.line(mask, (0, 128), (150, 128), 1, 14)  # the shaft, from the border
    cv2.line(mask, (150, 119), (186, 104), 1, 4)  # upper jaw: it ends on the lower one
    cv2.line(mask, (150, 137), (187, 105), 1, 4)  # lower jaw ...
    cv2.line(mask, (187, 105), (212, 98), 1, 4)  # ... reaching beyond
    _, holes = cv2.connectedComponents((1 - mask).astype(np.uint8), connectivity=4)
    ys, xs = np.nonzero((holes != holes[0, 0]) & (mask == 0))
    hole_end = (xs.max(), ys[xs == xs.max()].mean())  # where the jaws meet
    inst = localize(mask & content, content)
    assert len(inst) == 1 and len(inst[0].tips) == 2
    near, far = sorted(inst[0].tips)
    assert np.hypot(far[0] - 214, far[1] - 97) < 6.4  # the lower jaw's end
    assert np.hypot(near[0] - hole_end[0], near[1] - hole_end[1]) < 6.4


def test_a_window_in_a_closed_jaw_is_not_a_tip():
    """A fenestrated grasper, closed: a slot in the jaw, the mask solid in front of it."""
    mask, content = scene()
    cv2.line(mask, (0, 128), (200, 128), 1, 14)
    cv2.ellipse(mask, (170, 128), (14, 3), 0, 0, 360, 0, -1)  # the window
    inst = localize(mask & content, content)
    assert len(inst) == 1 and len(inst[0].tips) == 1
    assert np.hypot(inst[0].tips[0][0] - 207, inst[0].tips[0][1] - 128) < 6.4


def test_a_hooked_end_gives_its_extreme_point():
    """A U-shaped end (a clip applier with one jaw lost by the segmenter): the tip is the
    bend, the tool's extreme point, not where the skeleton stops after turning back."""
    mask, content = scene()
    cv2.line(mask, (0, 128), (150, 128), 1, 10)
    pts = np.array([(150, 128), (190, 128), (196, 122), (191, 116), (178, 116)], np.int32)
    cv2.polylines(mask, [pts], False, 1, 4)
    inst = localize(mask & content, content)
    assert len(inst) == 1
    (x, y), = inst[0].tips
    assert x > 194 and 115 < y < 129


def test_a_tool_that_stops_just_short_of_the_border_is_kept():
    mask, content = scene()
    t = tool(mask, "left", (6, 128), (120, 118), opening=0.0)
    near_border = border_distance(content) < 0.06 * 123  # the segmenter lost the rim pixels
    mask[near_border] = 0
    inst = localize(mask & content, content)
    assert_found(inst, [t], mask.shape)


def test_a_jaw_end_just_entering_the_view_is_a_tip_a_rim_of_noise_is_not():
    # A tool parked outside the view with only its jaws' end inside the rim (5 px deep at a
    # radius of 123 px): its skeleton never leaves the entry zone, yet it is a tip, at the
    # part's innermost pixel. A rim of noise thinner than a speck's radius is not.
    entering = LocalizerParams(entering_tips=True)
    mask, content = scene()
    t = tool(mask, "right", (250, 128), (150, 128), opening=0.0)
    c, r = 128.0, 0.48 * 256
    depth = 5
    cv2.circle(mask, (int(round(c - r - 6)), 128), 11, 1, -1)  # reaches r - depth
    assert [i.side for i in localize(mask & content, content)] == ["right"]  # off by default
    inst = localize(mask & content, content, params=entering)
    left = [i for i in inst if i.side == "left"]
    assert len(left) == 1 and len(left[0].tips) == 1, inst
    assert math.dist(left[0].tips[0], (c - r + depth, 128)) <= 1.5, left[0].tips
    assert_found([i for i in inst if i.side == "right"], [t], mask.shape)

    mask, content = scene()
    t = tool(mask, "right", (250, 128), (150, 128), opening=0.0)
    rim = (border_distance(content) < 1.5) & content
    rim[:, 128:] = False
    rim[:40] = False
    mask[rim] = 1  # a 1.5 px rim along the left quarter
    inst = localize(mask & content, content, params=entering)
    assert_found(inst, [t], mask.shape)


def test_a_piece_broken_off_a_shaft_at_the_rim_is_not_a_tool_entering():
    # The segmenter's mask of a shaft close to the lens breaks up at the rim: a piece of it
    # beside the shaft (about a half-width away) only "enters the view". It is part of that
    # tool, not a second instrument (it would take the side "left" from the real tool).
    mask, content = scene()
    t = tool(mask, "right", (250, 128), (150, 128), opening=0.0)
    c, r = 128.0, 0.48 * 256
    a = math.asin(30 / r)
    cv2.circle(mask, (round(c + (r + 5) * math.cos(a)), round(c + (r + 5) * math.sin(a))),
               11, 1, -1)
    inst = localize(mask & content, content, params=LocalizerParams(entering_tips=True))
    assert_found(inst, [t], mask.shape)


def test_a_deep_region_at_the_rim_is_not_a_tool_entering_nor_displaces_one():
    # A false-positive region over the top of the view (its skeleton stays near the border,
    # but it reaches 0.6 of the radius in): no tool entering. Were it one, it would still
    # rank after the graph's instruments, never taking a real tool's place.
    import dataclasses
    on = LocalizerParams(entering_tips=True)
    mask, content = scene()
    mask[:80] = 1
    assert localize(mask & content, content, params=on) == []
    mask, content = scene()
    tools = [tool(mask, "left", (6, 150), (90, 140), opening=0.0),
             tool(mask, "right", (250, 150), (170, 140), opening=0.0)]
    mask[:80] = 1
    deep = dataclasses.replace(on, entering_max_depth_radius_fraction=0.9)
    for params in (on, deep):
        assert_found(localize(mask & content, content, params=params), tools, mask.shape)
    with pytest.raises(ValueError, match="entering_gap_half_widths"):
        LocalizerParams(entering_gap_half_widths=-1.0)


def test_a_window_at_the_front_of_a_closed_jaw_gives_the_front():
    """The window reaches almost to the front (CholecSeg8k frame 16): the skeleton ends in the
    loop round it, whose far junction is refined outwards to the tool's end."""
    mask, content = scene()
    cv2.line(mask, (0, 128), (200, 128), 1, 14)
    cv2.ellipse(mask, (186, 128), (12, 3), 0, 0, 360, 0, -1)
    inst = localize(mask & content, content)
    assert len(inst) == 1 and len(inst[0].tips) == 1
    # at the mask's end (x = 207), not at the junction a few px behind it
    assert np.hypot(inst[0].tips[0][0] - 207, inst[0].tips[0][1] - 128) < 2.0


def test_skeleton_by_region_is_the_whole_masks_skeleton():
    """skeletonize_mask thins each region in its bounding box: the same skeleton as Lee's
    thinning of the whole mask, on tool masks and on random blobs."""
    from skimage.morphology import skeletonize
    rng = np.random.default_rng(5)
    masks = [random_scene(rng, (256, 256)).mask for _ in range(40)]
    masks += [cv2.resize((rng.random((16, 16)) > 0.6).astype(np.uint8), (128, 128),
                         interpolation=cv2.INTER_NEAREST) > 0 for _ in range(40)]
    for m in masks:
        np.testing.assert_array_equal(skeletonize_mask(m),
                                      skeletonize(m.astype(bool), method="lee").astype(bool))
    assert not skeletonize_mask(np.zeros((8, 8), bool)).any()


# -- real masks: frames that the image fills, masks that stop short ---------------------------

def _filled_frame(h=288, w=360, seed=0):
    """A frame the image fills (no black surround), textured tissue, with a dark region (a
    shadow, dark tissue, level ~35) in its top-left, as EndoVis and dVRK frames."""
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(120, 200, (36, 45, 3), dtype=np.uint8), (w, h))
    cv2.ellipse(img, (110, 40), (110, 70), 0, 0, 360, (30, 25, 35), -1)
    return img


def test_a_frame_the_image_fills_is_all_content_and_bars_are_cut():
    from endo_drake.vision.content import visible_area
    img = _filled_frame()
    assert not find_content_area(img).mask[40, 110]  # the dark region is cut out of the "disc"
    area = visible_area(img)
    assert area.circle is None and area.mask.all()
    barred = img.copy()
    barred[:, :6] = 2  # a capture card's black margins
    barred[:, -4:] = 0
    area = visible_area(barred)
    assert not area.mask[:, :6].any() and not area.mask[:, -4:].any()
    assert area.mask[:, 6:-4].all()
    # a disc on black keeps its disc
    disc = np.zeros_like(img)
    cv2.circle(disc, (180, 144), 130, (150, 120, 160), -1)
    assert visible_area(disc).circle is not None


def test_a_tip_pointing_into_dark_tissue_is_found():
    """The jaw points into the dark region: with that region taken as outside the content
    (find_content_area) the tip lies on the "border" and the whole tool is an entry."""
    from endo_drake.vision.pipeline import localize_frame
    img = _filled_frame()
    mask = np.zeros(img.shape[:2], np.uint8)
    t = draw_tool(mask, "left", (0, 200), (95, 90), 26, 36, 10, 0.0)
    assert t.tips[0][1] < 90
    img[mask > 0] = (170, 170, 175)
    old = localize_frame(img, mask, size=256, content=find_content_area(img))
    new = localize_frame(img, mask, size=256)
    assert_found(new.instruments, [t], mask.shape)
    assert not old.instruments or math.dist(old.instruments[0].tips[0], t.tips[0]) > 0.025 * 360


def test_a_shaft_that_stops_short_of_the_frame_edge_is_bridged_along_its_axis():
    """A bright scene: the segmenter loses the shaft's last pixels at the frame's edge (dVRK
    frame 01), further than the rim rule's tenth of the radius; the shaft's axis reaches the
    edge within half its length."""
    mask, content = scene(circle=False)
    t = tool(mask, "right", (200, -20), (120, 150), opening=0.0)
    mask[:30] = 0  # 30 px = 0.21 of the radius of the 256 x 256 frame
    inst = localize(mask, content)
    assert_found(inst, [t], mask.shape)


def test_a_shaft_cut_by_a_highlight_is_joined():
    mask, content = scene(circle=False)
    t = tool(mask, "left", (-10, 60), (170, 170), opening=0.0)
    cv2.line(mask, (40, 150), (110, 40), 0, 14)  # a gap across the shaft
    inst = localize(mask, content)
    assert_found(inst, [t], mask.shape)

# The end of a segmenter's mask at 256 px with the jaws opened a little (EndoVis'15 dataset2,
# frame 63, as a segmenter trained on dataset1 saw it): the upper jaw is a few pixels long,
# too short for the skeleton to branch into it.
NOTCHED_END = """
................................###############
...............................################
.............................##################
..........#####################################
.........######################################
........#######################################
.......########################################
.......########################################
.......########################################
........#######################################
.........######################################
...........####################################
............###################################
.............##################################
.............##################################
.............##################################
............###################################
..........#####################################
........#######################################
.......########################################
......#####################.......#############
.....#################.............############
.....##############.................###########
.....###########......................#########
.....########...........................#######
"""


def _notched_tool():
    rows = NOTCHED_END.split()
    mask = np.zeros((256, 256), np.uint8)
    for i, row in enumerate(rows):
        mask[135 + i, 118:118 + len(row)] = [c == "#" for c in row]
        if row[-1] == "#":
            mask[135 + i, 118 + len(row):] = 1  # the shaft goes on to the frame's edge
    return mask


def test_jaws_too_short_for_the_skeleton_are_the_notched_ends_prongs():
    mask = _notched_tool()
    content = np.ones_like(mask, bool)
    (inst,) = localize(mask, content)
    tips = sorted(inst.tips, key=lambda t: t[1])
    assert len(tips) == 2
    assert math.dist(tips[0], (125, 142)) < 3 and math.dist(tips[1], (123, 157)) < 3


def test_a_notch_where_another_tool_meets_is_not_split():
    """Two closed tools whose ends meet (a synthetic scene of the evaluation): the notch
    between them is not a jaw, and neither tool gets a second tip."""
    mask, content = scene()
    left = draw_tool(mask, "left", (21.2, 136.8), (138.0, 114.6), 21.2, 25.7, 9.9, 0.0)
    right = draw_tool(mask, "right", (239.1, 74.7), (151.0, 98.4), 14.4, 23.1, 5.4, 0.0)
    found = localize(mask & content, content)
    assert all(len(i.tips) == 1 for i in found), [i.tips for i in found]
    assert len(match_frame([t for i in found for t in i.tips], [*left.tips, *right.tips],
                           mask.shape, "distance")) >= 1


def test_a_mask_of_noise_gives_no_tips_and_fast():
    """Issue 29, item 3: noise masks took 13 s (256 px) to over a minute (1080p) and gave
    tips. A mask with more regions and holes than a tenth of the content's area in specks is
    refused at once, at any size; a tool with a few dozen specks round it is not."""
    import time
    rng = np.random.default_rng(0)
    for size in (256, 1080):
        for density in (0.02, 0.5, 0.9, 0.99):
            t0 = time.perf_counter()
            loc = localize_detailed(rng.random((size, size)) < density)
            assert loc.instruments == [] and loc.rejected.startswith("noise")
            assert time.perf_counter() - t0 < 2.0  # (it took seconds to minutes)
    mask, content = scene()
    t = tool(mask, "left", (6, 128), (120, 118), opening=0.0)
    for _ in range(40):  # the specks of a poor segmenter
        x, y = (int(v) for v in rng.integers(20, 236, 2))
        cv2.circle(mask, (x, y), 1, 1, -1)
    loc = localize_detailed(mask & content, content)
    assert loc.rejected == ""
    assert_found(loc.instruments, [t], mask.shape)
