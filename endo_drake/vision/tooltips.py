"""Markerless tooltip localization from a tool mask (the paper, "Instrument localization pipeline").

mask -> skeleton (Lee 1994) -> pixel graph -> entry nodes where the tool crosses the content
border -> prune what no entry reaches -> leaves -> dot-product traversal leaf -> entry, labelling
the edges -> hidden leaves (2 or 3 neighbours whose edges carry different entries) and
4-neighbour overlaps are split, and the traversal runs again -> unmatched entries take their
furthest node -> at most max_tips tips per instrument, max_instruments instruments -> left/right.

Every length is relative to the content area's radius or to the tool's local width, so the same
code works at any resolution. Points are (x, y) = (column, row) in the mask's pixels.
"""

from __future__ import annotations

import dataclasses
import heapq
import math

import cv2
import numpy as np

from endo_drake.vision.content import border_distance
from endo_drake.vision.skeleton_graph import SkeletonGraph, build_graph, skeletonize_mask

__all__ = ["DEFAULT_PARAMS", "Instrument", "Localization", "LocalizerParams", "localize",
           "localize_detailed"]


@dataclasses.dataclass(frozen=True)
class Instrument:
    """One instrument: its side, entry point, tips (x, y) and longest entry->tip path (px;
    for a tool only entering the view, LocalizerParams.entering_tips, its tip's distance
    from the content border)."""

    side: str
    entry: tuple[float, float]
    tips: list[tuple[float, float]]
    chain_length: float


@dataclasses.dataclass
class Localization:
    """The instruments and the intermediate results (for overlays and debugging).

    Attributes:
        instruments: as localize() returns them.
        mask: the cleaned mask (inside the content, islands removed).
        skeleton: the mask's skeleton.
        graph: the final skeleton graph (after collapsing entries and splitting overlaps).
        entry_nodes: graph node ids of the entries.
        entry_zone: bool mask of the entry regions along the content border.
        hidden_leaves: positions of the nodes split as hidden leaves or overlaps.
        rejected: why the mask was not localized ("" when it was): a mask of noise.
    """

    instruments: list[Instrument]
    mask: np.ndarray
    skeleton: np.ndarray
    graph: SkeletonGraph
    entry_nodes: list[int]
    entry_zone: np.ndarray
    hidden_leaves: list[tuple[float, float]]
    rejected: str = ""


@dataclasses.dataclass(frozen=True)
class LocalizerParams:
    """The localizer's thresholds. Lengths are fractions of the content area's radius
    (`*_radius_fraction`), multiples of the tool's local half-width (`*_half_widths`: the
    distance from the skeleton to the mask's side there), or px where a floor keeps them
    meaningful on small images (`*_px`). The defaults are the tuned values (the ones the
    docstrings and comments of this module quote)."""

    # -- scale of the view: fractions of the content area's radius ----------------------------
    #: ring along the content border where the mask counts as touching it (real masks stop a
    #: few px short of the edge); and no narrower than border_band_min_px
    border_band_radius_fraction: float = 0.035
    border_band_min_px: float = 2.0
    #: length of skeleton path over which an edge's direction is measured (the traversal's
    #: dot products, crossings, a tip's direction); and at least tangent_window_min_px px
    tangent_window_radius_fraction: float = 0.04
    tangent_window_min_px: int = 3
    #: an island that comes this close to the content border is bridged to it
    island_gap_radius_fraction: float = 0.1
    #: that bridge runs down the border distance for at most this many such gaps
    border_bridge_max_gaps: float = 2.0
    #: a speck: a disc of this radius; smaller islands are never bridged, and the noise test
    #: counts the content's area in specks
    speck_radius_fraction: float = 0.02
    #: a hole in the mask smaller than this many specks' areas is a pinhole (a highlight or
    #: a glint the segmenter, or an annotator, left out of the tool), not a gap between two
    #: parts: it is filled, or its skeleton makes a cycle that splits the tool's own chain
    #: (0: no filling)
    max_pinhole_specks: float = 1.0
    #: passes of bridging islands (a second pass joins pieces to islands joined in the first)
    bridge_passes: int = 2
    #: an island is a shaft (bridged along its axis) when it is at least this many times as
    #: long as wide
    min_shaft_elongation: float = 3.0
    #: a mask with more regions and holes than this fraction of the content's area in specks
    #: is noise: real masks have at most a few dozen at any size (the segmenters on
    #: EndoVis'15: 34), noise thousands
    noise_parts_per_speck: float = 0.1

    # -- the graph: multiples of the local half-width --------------------------------------------
    #: entry zone: mask pixels within the border band plus this many half-widths
    entry_zone_half_widths: float = 1.5
    #: a self-loop (a hole in the mask) shorter than this is noise and dropped; a longer
    #: one gets a node at its far end
    min_self_loop_half_widths: float = 2.0
    #: a spur (leaf to junction) shorter than this many of the junction's half-widths is
    #: dropped
    max_spur_half_widths: float = 0.5
    #: an entry-to-entry edge (tools meeting tip to tip) is cut no nearer either entry than
    #: this many of that entry's half-widths
    bridge_end_margin_half_widths: float = 2.0
    #: ... at its narrowest stretch when that is at most this fraction of the shafts' median
    #: half-width (the jaws meet there), else half way
    bridge_narrowing_ratio: float = 0.8
    #: ... unless each tool's shaft leaves its straight line at its own corner: a path that
    #: runs further than this many of the shaft's half-widths from the line of its first
    #: third has turned off the shaft (ours, 2026-12-25) ...
    bridge_departure_half_widths: float = 3.0
    #: ... and the two corners lie more than this many of the shafts' half-widths apart
    #: along it: the piece between (a false blob, or the other tool's end at another depth)
    #: is neither tool's, and each tool's tip is its corner
    bridge_piece_half_widths: float = 2.0
    #: a corner's tip goes on along its shaft at most this many half-widths (the skeleton
    #: cuts a corner about one half-width inside the mask; further on lies the piece)
    bridge_corner_reach_half_widths: float = 1.0
    #: the narrowest stretch: half-widths within this fraction of the narrowest (and at least
    #: narrow_run_tolerance_min_px px) of it
    narrow_run_tolerance_fraction: float = 0.15
    narrow_run_tolerance_min_px: float = 1.0
    #: rounds of splitting hidden leaves and overlaps, each followed by a new traversal
    max_split_rounds: int = 3
    #: a cycle of one tool shorter than this is not the hole between jaws that meet
    min_jaw_cycle_half_widths: float = 2.0
    #: a second tip whose path is shorter than this fraction of the first's is a spur
    min_second_tip_path_fraction: float = 0.7
    #: a part of the mask that only enters the view (no skeleton beyond the entry zone: a
    #: jaw's end inside the rim) gets a tip at its innermost pixel (ours; off by default:
    #: with the shipped segmenter such parts are its false positives at the rim, README
    #: "Tooltip localization and stereo")
    entering_tips: bool = False
    #: ... unless it lies this close to another tool's part, in that tool's half-widths at
    #: its entry: a piece of that tool, not a tool of its own
    entering_gap_half_widths: float = 2.0
    #: ... or its innermost pixel lies deeper than this fraction of the radius: a jaw's end
    #: pokes a few px into the view (0.02-0.07 of the radius in the simulated loop), a
    #: region deeper than this whose skeleton stays near the border is not a tool entering
    entering_max_depth_radius_fraction: float = 0.1

    # -- tips: multiples of the local half-width -------------------------------------------------
    #: a leaf's direction is measured over this many half-widths of its edge (at least the
    #: tangent window: the skeleton's last pixels often hook)
    tip_direction_half_widths: float = 3.0
    #: from a leaf the tip moves on to the mask's edge, at most this many half-widths plus
    #: tip_reach_extra_px px
    tip_reach_half_widths: float = 2.0
    tip_reach_extra_px: float = 2.0
    #: that walk's first sample and step, px
    tip_walk_start_px: float = 1.0
    tip_walk_step_px: float = 0.5
    #: a hooked end: its last edge is at least this long (chord)...
    min_hook_edge_half_widths: float = 4.0
    #: ... and its extreme point along the chord lies more than this beyond the leaf
    min_hook_overshoot_half_widths: float = 0.5
    #: notched end: the tool's half-width is the largest along this many half-widths of
    #: skeleton from the end (the `width` of the notch fields below)
    notch_width_search_half_widths: float = 6.0
    #: the tool's axis runs from the skeleton this many widths behind the end (at least
    #: notch_axis_back_min_px px: near the end the skeleton bends into a prong)
    notch_axis_back_half_widths: float = 8.0
    notch_axis_back_min_px: int = 3
    #: the notch is searched in the mask within this many widths of the tip; other
    #: instruments within this plus one width rule it out
    notch_search_radius_half_widths: float = 2.0
    #: a notch is deeper than this many widths and than min_notch_depth_px px
    min_notch_depth_half_widths: float = 0.5
    min_notch_depth_px: float = 1.5
    #: its mouth's corners lie at least this many depths ahead of its bottom (opens forward)
    notch_mouth_ahead_depths: float = 0.5
    #: the two prongs' tips lie at most this many widths apart (and at least one): further
    #: apart is another tool touching this one's end
    max_jaw_tip_gap_half_widths: float = 2.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_pinhole_specks) and self.max_pinhole_specks >= 0.0):
            raise ValueError(f"LocalizerParams.max_pinhole_specks must be finite and >= 0, "
                             f"got {self.max_pinhole_specks}")
        for name in ("bridge_departure_half_widths", "bridge_piece_half_widths"):
            if not getattr(self, name) > 0.0:  # (inf: the corner rule off)
                raise ValueError(f"LocalizerParams.{name} must be > 0, got "
                                 f"{getattr(self, name)}")
        reach = self.bridge_corner_reach_half_widths
        if not (math.isfinite(reach) and reach >= 0.0):
            raise ValueError(f"LocalizerParams.bridge_corner_reach_half_widths must be finite "
                             f"and >= 0, got {reach}")
        if not self.entering_gap_half_widths >= 0.0:
            raise ValueError(f"LocalizerParams.entering_gap_half_widths must be >= 0, got "
                             f"{self.entering_gap_half_widths}")
        if not self.entering_max_depth_radius_fraction > self.speck_radius_fraction:
            raise ValueError(f"LocalizerParams.entering_max_depth_radius_fraction must be > "
                             f"speck_radius_fraction ({self.speck_radius_fraction}), got "
                             f"{self.entering_max_depth_radius_fraction}")


#: the tuned parameters (the default of every function that takes `params`)
DEFAULT_PARAMS = LocalizerParams()


def _mask_parts(mask: np.ndarray) -> int:
    """Regions (8-connected) and holes (4-connected background parts) of a bool mask."""
    m8 = mask.astype(np.uint8)
    regions, _ = cv2.connectedComponents(m8, connectivity=8)
    holes, _ = cv2.connectedComponents(1 - m8, connectivity=4)
    return regions - 1 + holes - 1


def localize(mask: np.ndarray, content: np.ndarray | None = None, max_instruments: int = 2,
             max_tips: int = 2, params: LocalizerParams = DEFAULT_PARAMS) -> list[Instrument]:
    """The instruments in a binary tool mask: side ("left"/"right"), entry and tips.

    Args:
        mask: (H, W) tool mask (nonzero = tool).
        content: (H, W) bool visible area; None: the whole frame.
        max_instruments, max_tips: at most this many instruments, tips per instrument.
        params: the thresholds (LocalizerParams; the tuned ones by default).

    Never raises on the mask's content (empty, full, loops, tips on the border); raises
    ValueError for arrays of the wrong shape.
    """
    return localize_detailed(mask, content, max_instruments, max_tips, params).instruments


def _tangent(path: np.ndarray, window: int) -> np.ndarray:
    """Unit direction of a pixel path leaving its first point."""
    k = min(len(path) - 1, window)
    if k < 1:
        return np.zeros(2)
    d = path[k] - path[0]
    n = np.linalg.norm(d)
    return d / n if n > 0 else np.zeros(2)


_BORDER_CACHE: dict[tuple, object] = {}  # border distances and their gradients


def _border_distance_cached(content: np.ndarray) -> np.ndarray:
    """border_distance, remembered for the last few content areas (a video has one)."""
    key = (content.shape, hash(np.packbits(content).tobytes()))
    if key not in _BORDER_CACHE:
        if len(_BORDER_CACHE) >= 8:
            _BORDER_CACHE.pop(next(iter(_BORDER_CACHE)))
        _BORDER_CACHE[key] = border_distance(content)
        _BORDER_CACHE[key].setflags(write=False)
    return _BORDER_CACHE[key]


def _border_gradient_cached(content: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d/dx, d/dy) of the content's border distance, remembered with it."""
    key = ("gradient", content.shape, hash(np.packbits(content).tobytes()))
    if key not in _BORDER_CACHE:
        if len(_BORDER_CACHE) >= 16:
            _BORDER_CACHE.pop(next(iter(_BORDER_CACHE)))
        gy, gx = np.gradient(_border_distance_cached(content).astype(float))
        _BORDER_CACHE[key] = (gx, gy)
    return _BORDER_CACHE[key]


class _Pipeline:
    """State of one localization run."""

    def __init__(self, mask: np.ndarray, content: np.ndarray, max_instruments: int,
                 max_tips: int, params: LocalizerParams = DEFAULT_PARAMS) -> None:
        self.max_instruments, self.max_tips = max_instruments, max_tips
        self.params = prm = params
        self.content = content
        self.h, self.w = mask.shape
        self.radius = max(float(np.sqrt(content.sum() / np.pi)), 1.0)
        # real masks stop a few px short of the edge
        self.band = max(prm.border_band_min_px, prm.border_band_radius_fraction * self.radius)
        self.window = max(prm.tangent_window_min_px,
                          int(round(prm.tangent_window_radius_fraction * self.radius)))
        self.dist_border = _border_distance_cached(content)
        self.mask = mask & content
        self._measure_widths()
        self.hidden: list[tuple[float, float]] = []
        self._parts: np.ndarray | None = None  # part_labels of the cleaned mask
        self.split_nodes: set[int] = set()  # copies made by splitting: tips where they are
        # node -> the unit direction its tip lies in (the far end of a loop: away from its
        # base; a bridge's corner: along its shaft)
        self.outward: dict[int, np.ndarray] = {}
        # a bridge's corner -> the other tool's part of the bridge (n, 2): its walk stops
        # where that is nearer than the corner itself
        self.beyond_corner: dict[int, np.ndarray] = {}

    def _measure_widths(self) -> None:
        """Distance to the tool's sides, the content's exterior counting as tool (the tool
        goes on outside the view): about the half-width anywhere along the tool."""
        ext = np.pad((self.mask | ~self.content).astype(np.uint8), 1, constant_values=1)
        self.half_width = np.minimum(cv2.distanceTransform(ext, cv2.DIST_L2, 3)[1:-1, 1:-1],
                                     self.radius)

    def hw(self, p: np.ndarray) -> float:
        """Local tool half-width at a point, px."""
        x = min(max(int(round(float(p[0]))), 0), self.w - 1)  # (np.clip is slow on scalars)
        y = min(max(int(round(float(p[1]))), 0), self.h - 1)
        return max(float(self.half_width[y, x]), 1.0)

    # -- mask and entries ----------------------------------------------------------------------

    def clean_mask(self) -> None:
        """Fill the mask's pinholes (holes smaller than max_pinhole_specks specks), then keep
        the mask's islands that touch the content border, and the pieces of a tool whose
        mask the segmenter broke or ended short of the border:
        - an island that stops just short of the border (within a tenth of the radius: the
          segmenter lost the tool's last pixels at the dark rim, or tissue hides it there)
          and is not a speck: a bridge as wide as the island joins it to the border;
        - an elongated island (a shaft: at least three times as long as wide) whose axis,
          continued from one end, reaches the border or a kept island within the island's
          length: the bridge follows the axis (a shaft cut by a highlight, or ending
          short of the frame's edge in a bright scene)."""
        self.fill_pinholes()
        ring = self.dist_border <= self.band
        mask8 = self.mask.astype(np.uint8)
        n, labels = cv2.connectedComponents(mask8, connectivity=8)
        touching = set(np.unique(labels[self.mask & ring]).tolist()) - {0}
        keep = np.isin(labels, list(touching)) & self.mask
        if n - 1 == len(touching):
            self.mask = keep
            return
        _, labels, stats, _ = cv2.connectedComponentsWithStats(mask8, connectivity=8)
        prm = self.params
        near = prm.island_gap_radius_fraction * self.radius
        min_area = np.pi * (prm.speck_radius_fraction * self.radius) ** 2
        # the largest islands first: a shaft joined to the border can anchor a piece beyond
        order = sorted((lab for lab in range(1, n) if lab not in touching
                        and stats[lab, cv2.CC_STAT_AREA] >= min_area),
                       key=lambda lab: -stats[lab, cv2.CC_STAT_AREA])
        for _ in range(prm.bridge_passes):  # later passes join pieces to islands joined before
            left = []
            for label in order:
                x0, y0, bw, bh = (int(v) for v in stats[label, :4])
                box = (slice(y0, y0 + bh), slice(x0, x0 + bw))
                island = labels[box] == label
                inner = cv2.distanceTransform(np.pad(island, 1).astype(np.uint8),
                                              cv2.DIST_L2, 3)
                width = max(1, int(round(float(inner.max()))))
                ys, xs = np.nonzero(island)
                d = self.dist_border[box][ys, xs]
                k = int(np.argmin(d))
                if d[k] <= near:
                    start = np.array([x0 + xs[k], y0 + ys[k]], float)
                    bridge = (start, self._to_border(start, prm.border_bridge_max_gaps * near))
                    thickness = width
                else:  # the shaft goes on as wide as it is
                    bridge = self._axis_bridge(np.column_stack([xs + x0, ys + y0]), width,
                                               keep)
                    thickness = 2 * width
                if bridge is None:
                    left.append(label)
                    continue
                line = np.zeros(keep.shape, np.uint8)
                cv2.line(line, tuple(int(v) for v in np.round(bridge[0])),
                         tuple(int(v) for v in np.round(bridge[1])), 1, thickness)
                keep[box] |= island
                keep |= line.astype(bool) & self.content
            if len(left) == len(order):
                break
            order = left
        bridged = bool((keep & ~self.mask).any())
        self.mask = keep
        if bridged:
            self._measure_widths()

    def fill_pinholes(self) -> None:
        """Fill the holes (4-connected background parts inside the content, not touching the
        image's edge, nor the outside at a corner) smaller than max_pinhole_specks specks'
        areas. A tool's shaft or jaw with a few glints left out then gets one skeleton
        chain, not a ladder of small cycles whose junctions the traversal takes for other
        tools' crossings (EndoVis'15: the silver instrument's windows and highlights)."""
        specks = self.params.max_pinhole_specks
        if specks <= 0 or not self.mask.any():
            return
        max_area = specks * np.pi * (self.params.speck_radius_fraction * self.radius) ** 2
        n, labels, stats, _ = cv2.connectedComponentsWithStats(
            (~self.mask).astype(np.uint8), connectivity=4)
        x, y, bw, bh, area = (stats[1:, k] for k in range(5))
        small = (area < max_area) & (x > 0) & (y > 0) & (x + bw < self.w) & (y + bh < self.h)
        if not small.any():
            return
        lut = np.zeros(n, bool)
        lut[1:] = small
        # a part of the content's outside is not a hole of the tool
        lut[np.unique(labels[~self.content])] = False
        holes = lut[labels]
        # a hole that touches the outside at a corner is a notch of the mask's ragged edge,
        # not a glint inside it
        outside = (~self.mask & ~holes).astype(np.uint8)
        near = cv2.dilate(outside, np.ones((3, 3), np.uint8)).astype(bool)
        pockets = np.unique(labels[holes & near])
        lut[pockets] = False
        holes = lut[labels]
        if holes.any():
            self.mask = self.mask | holes
            self._measure_widths()

    def _axis_bridge(self, points: np.ndarray, width: int, keep: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray] | None:
        """(start, end) of the bridge along an elongated island's axis (points (N, 2) x, y)
        from its end to the content border or a kept pixel, when that is within the island's
        length; else None."""
        if len(points) < 3:
            return None
        c = points.mean(axis=0)
        cov = np.cov((points - c).T)
        axis = np.linalg.eigh(cov)[1][:, 1]  # the direction of largest spread
        along = (points - c) @ axis
        length = float(along.max() - along.min())
        if length < self.params.min_shaft_elongation * 2 * width:  # width is the half-width
            return None
        best = None
        for sign, t in ((1.0, along.max()), (-1.0, along.min())):
            start = c + t * axis
            direction = sign * axis
            for step in np.arange(1.0, length, 1.0):  # px by px
                q = start + step * direction
                x, y = int(round(q[0])), int(round(q[1]))
                if (0 <= x < self.w and 0 <= y < self.h and self.dist_border[y, x] > self.band
                        and not keep[y, x]):
                    continue  # neither the border nor a kept island yet
                if best is None or step < best[0]:
                    best = (step, start, q)
                break
        return None if best is None else (best[1], best[2])

    def _to_border(self, p: np.ndarray, max_length: float) -> np.ndarray:
        """From p down the border distance's gradient to the content border (at most
        max_length px)."""
        gx, gy = _border_gradient_cached(self.content)
        q = p.copy()
        for _ in range(int(np.ceil(max_length))):
            x = int(np.clip(round(q[0]), 0, self.w - 1))
            y = int(np.clip(round(q[1]), 0, self.h - 1))
            if self.dist_border[y, x] <= 0.5:  # on the border (within half a px)
                break
            step = np.array([gx[y, x], gy[y, x]])
            norm = np.linalg.norm(step)
            if norm < 1e-9:
                break
            q = q - step / norm
        return q

    def entry_zone(self) -> np.ndarray:
        """Mask pixels near the border, within the band plus entry_zone_half_widths local
        half-widths."""
        return self.mask & (self.dist_border
                            <= self.band + self.params.entry_zone_half_widths * self.half_width)

    def collapse_entries(self, g: SkeletonGraph, zone: np.ndarray) -> list[int]:
        """One entry node per connected part of the entry zone, at the centroid of the graph
        nodes inside it (or where an edge crosses it); returns the entry node ids."""
        n, labels = cv2.connectedComponents(zone.astype(np.uint8), connectivity=8)
        members: dict[int, list[int]] = {}
        for node, p in g.pos.items():
            lab = labels[int(round(p[1])), int(round(p[0]))]
            if lab:
                members.setdefault(int(lab), []).append(node)
        for lab in range(1, n):
            if lab in members:
                continue
            # No node inside: split an edge that passes through, nearest the border.
            best = None
            for eid, e in g.edges.items():
                ij = np.round(e.path).astype(int)
                inside = labels[ij[:, 1], ij[:, 0]] == lab
                if inside.any():
                    idx = np.flatnonzero(inside)
                    k = idx[np.argmin(self.dist_border[ij[idx, 1], ij[idx, 0]])]
                    if 0 < k < len(e.path) - 1:
                        best = (eid, int(k))
                        break
            if best is not None:
                eid, k = best
                e = g.edges[eid]
                mid = g.add_node(e.path[k])
                g.remove_edge(eid)
                g.add_edge(e.u, mid, e.path[: k + 1])
                g.add_edge(mid, e.v, e.path[k:])
                members[lab] = [mid]
        entries = []
        contact = self.dist_border <= self.band
        for lab, nodes in members.items():
            # The entry point: where the tool crosses the border (the paper collapses the
            # nodes at their centroid; the crossing is steadier for left/right).
            ys, xs = np.nonzero((labels == lab) & contact)
            point = (np.array([xs.mean(), ys.mean()]) if xs.size
                     else np.mean([g.pos[m] for m in nodes], axis=0))
            entry = g.add_node(point)
            group = set(nodes)
            for m in nodes:
                for eid in list(g.adj[m]):
                    e = g.edges[eid]
                    other = e.other(m)
                    path = e.path_from(m)
                    g.remove_edge(eid)
                    if other not in group:
                        g.add_edge(entry, other, path)
                g.remove_node(m)
            entries.append(entry)
        return entries

    # -- graph clean-up --------------------------------------------------------------------------

    @staticmethod
    def prune_unreachable(g: SkeletonGraph, entries: list[int]) -> None:
        """Delete nodes no entry reaches."""
        reach = g.reachable(entries)
        for n in [n for n in g.pos if n not in reach]:
            g.remove_node(n)

    def simplify(self, g: SkeletonGraph, entries: set[int]) -> None:
        """Drop self-loops and short spurs off junctions; merge junctions joined by an edge
        shorter than the local half-width (two close forks are one crossing)."""
        prm = self.params
        changed = True
        while changed:
            changed = False
            for eid, e in list(g.edges.items()):
                if eid not in g.edges:
                    continue
                if e.u == e.v:
                    # A loop: a hole in the mask (a hollow jaw, a clip). Small ones are noise;
                    # a real one gets a node at its far end, which can be a tip.
                    g.remove_edge(eid)
                    if e.length >= prm.min_self_loop_half_widths * self.hw(g.pos[e.u]):
                        half = np.concatenate([[0.0], np.cumsum(np.linalg.norm(
                            np.diff(e.path, axis=0), axis=1))])
                        k = int(np.searchsorted(half, 0.5 * half[-1]))
                        k = min(max(k, 1), len(e.path) - 2)
                        far = g.add_node(e.path[k])
                        g.add_edge(e.u, far, e.path[: k + 1])
                        g.add_edge(far, e.u, e.path[k:])
                        d = e.path[k] - g.pos[e.u]
                        self.outward[far] = d / max(np.linalg.norm(d), 1e-9)
                    changed = True
                    continue
                du, dv = g.degree(e.u), g.degree(e.v)
                for leaf, junction, dl, dj in ((e.u, e.v, du, dv), (e.v, e.u, dv, du)):
                    if (dl == 1 and dj >= 3 and leaf not in entries
                            and e.length < prm.max_spur_half_widths * self.hw(g.pos[junction])):
                        g.remove_node(leaf)
                        changed = True
                        break
                else:
                    if (du >= 3 and dv >= 3 and e.u not in entries and e.v not in entries
                            and e.length < self.hw(0.5 * (g.pos[e.u] + g.pos[e.v]))):
                        self.merge(g, e.u, e.v, eid)
                        changed = True

    @staticmethod
    def merge(g: SkeletonGraph, a: int, b: int, eid: int) -> None:
        """Contract edge eid between a and b into a (at their midpoint)."""
        g.remove_edge(eid)
        g.pos[a] = 0.5 * (g.pos[a] + g.pos[b])
        for e2 in list(g.adj[b]):
            e = g.edges[e2]
            other = e.other(b)
            path = e.path_from(b)
            g.remove_edge(e2)
            g.add_edge(a, a if other == b else other, path)
        g.remove_node(b)

    def split_bridges(self, g: SkeletonGraph, entries: set[int]) -> None:
        """An edge from one entry straight to another is two tools meeting tip to tip (the
        paper's pin passing; every entry is an instrument): cut it into two leaves at its
        narrowest stretch (the jaws), or halfway when it is equally wide throughout. But
        where each shaft turns off its straight line at its own corner (bridge_corners), more
        than bridge_piece_half_widths of the shafts' half-width apart, the piece between
        them lies on neither tool's line (a false blob, or the other tool's end at another
        depth): each tool ends at its own corner and the piece is left out."""
        prm = self.params
        for eid, e in list(g.edges.items()):
            if e.u == e.v or e.u not in entries or e.v not in entries or len(e.path) < 5:
                continue
            widths = np.array([self.hw(p) for p in e.path])
            along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(e.path, axis=0),
                                                                    axis=1))])
            margin = prm.bridge_end_margin_half_widths
            inner = np.flatnonzero((along > margin * widths[0])
                                   & (along < along[-1] - margin * widths[-1]))
            if not inner.size:
                continue
            narrow = widths[inner].min()
            shafts = min(np.median(widths[: max(2, inner[0])]),
                         np.median(widths[inner[-1]:]))
            if narrow <= prm.bridge_narrowing_ratio * shafts:
                # The middle of the narrowest stretch: where the two (thin) jaws meet.
                tolerance = max(prm.narrow_run_tolerance_min_px,
                                prm.narrow_run_tolerance_fraction * narrow)
                run = inner[widths[inner] <= narrow + tolerance]
            else:
                run = np.flatnonzero(along >= 0.5 * along[-1])[:1]
            a = b = int(run[len(run) // 2])  # one cut: both tools end there
            corners = self.bridge_corners(e.path, widths, along)
            at_corners = corners is not None and (along[corners[1][0]] - along[corners[0][0]]
                                                  > prm.bridge_piece_half_widths * shafts)
            if at_corners:
                (a, out_a), (b, out_b) = corners
            self.hidden += [(float(e.path[i][0]), float(e.path[i][1])) for i in sorted({a, b})]
            g.remove_edge(eid)
            na, nb = g.add_node(e.path[a]), g.add_node(e.path[b])
            self.split_nodes |= {na, nb}
            if at_corners:  # each goes on along its shaft; the piece between is neither's
                self.outward[na], self.outward[nb] = out_a, out_b
                self.beyond_corner[na] = np.asarray(e.path[b:], float)
                self.beyond_corner[nb] = np.asarray(e.path[: a + 1], float)
            g.add_edge(e.u, na, e.path[: a + 1])
            g.add_edge(nb, e.v, e.path[b:])

    def bridge_corners(self, path: np.ndarray, widths: np.ndarray, along: np.ndarray
                       ) -> tuple[tuple[int, np.ndarray], tuple[int, np.ndarray]] | None:
        """Where each of two tools joined end to end leaves its shaft's straight line: the
        indices a <= b into `path` (from the first entry) of the first tool's corner and the
        second's, both inside the path, each with its shaft's unit direction towards its
        corner: ((a, direction), (b, direction)); None when either path stays within
        bridge_departure_half_widths of its line (collinear shafts, or a turn too slight
        to tell from jaws on a wrist) or the corners overlap (the lines run past each
        other). `widths`: the half-width at each path point, `along` its arc length, px.
        Each line is fitted to the first third of the whole bridge: a tool shorter than
        that (just entering the view) rarely gets a corner, and the narrowest cut stands."""
        first = self._corner(path, widths, along)
        if first is None:
            return None
        last = self._corner(path[::-1], widths[::-1], along[-1] - along[::-1])
        if last is None:
            return None
        a, b = first[0], len(path) - 1 - last[0]  # (_corner's index is at least 1)
        return (first, (b, last[1])) if a <= b else None

    def _corner(self, path: np.ndarray, widths: np.ndarray, along: np.ndarray
                ) -> tuple[int, np.ndarray] | None:
        """The index at which a path from an entry turns off its shaft: once a point lies
        more than bridge_departure_half_widths of the shaft's (median) half-widths off the
        line of the path's first third, the path up to it is simplified (Douglas-Peucker,
        one half-width) and its first corner returned, with that line's unit direction
        along the path; None where no point is that far off."""
        prm = self.params
        fit = np.flatnonzero((along >= prm.bridge_end_margin_half_widths * widths[0])
                             & (along <= along[-1] / 3.0))
        if fit.size < 5:
            return None
        pts = np.asarray(path, float)
        centre = pts[fit].mean(axis=0)
        _, _, vt = np.linalg.svd(pts[fit] - centre, full_matrices=False)
        direction = vt[0] if float((pts[fit[-1]] - pts[fit[0]]) @ vt[0]) >= 0.0 else -vt[0]
        normal = np.array([-direction[1], direction[0]])
        off = np.abs((pts - centre) @ normal)
        half_width = float(np.median(widths[fit]))
        beyond = np.flatnonzero((off > prm.bridge_departure_half_widths * half_width)
                                & (np.arange(len(pts)) > fit[-1]))
        if not beyond.size:
            return None
        k = int(beyond[0])
        while k > 1:
            chord = pts[k] - pts[0]
            n = np.array([-chord[1], chord[0]]) / max(float(np.linalg.norm(chord)), 1e-9)
            dev = np.abs((pts[1:k] - pts[0]) @ n)
            if float(dev.max()) <= half_width:
                break
            k = 1 + int(np.argmax(dev))
        return k, direction

    # -- traversal -----------------------------------------------------------------------------

    def traverse(self, g: SkeletonGraph, leaf: int, entries: set[int]
                 ) -> tuple[int, list[int], float] | None:
        """Dot-product recursive traversal from a leaf: (entry, edge ids, length) or None."""
        if not g.adj[leaf]:
            return None
        cur, e_in = leaf, g.adj[leaf][0]
        visited, edges, length = {leaf}, [], 0.0
        while True:
            e = g.edges[e_in]
            nxt = e.other(cur)
            edges.append(e_in)
            length += e.length
            if nxt in entries:
                return nxt, edges, length
            if nxt in visited:
                return None
            visited.add(nxt)
            arriving = -_tangent(e.path_from(nxt), self.window)
            best, best_dot = None, -np.inf
            for cand in g.adj[nxt]:
                if cand == e_in:
                    continue
                c = g.edges[cand]
                if c.other(nxt) in visited and c.other(nxt) not in entries:
                    continue
                dot = float(arriving @ _tangent(c.path_from(nxt), self.window))
                if dot > best_dot:
                    best, best_dot = cand, dot
            if best is None:
                return None
            cur, e_in = nxt, best

    def match(self, g: SkeletonGraph, entries: set[int]
              ) -> tuple[dict[int, list[tuple[int, float]]], dict[int, set[int]],
                         dict[int, set[int]]]:
        """Traverse from every leaf. Returns matches entry -> [(leaf, length)], the labels of
        the traversed edges (edge -> entries), and those plus the edges at each entry."""
        matches: dict[int, list[tuple[int, float]]] = {e: [] for e in entries}
        traversed: dict[int, set[int]] = {}
        for leaf in [n for n in g.pos if g.degree(n) == 1 and n not in entries]:
            found = self.traverse(g, leaf, entries)
            if found is None:
                continue
            entry, path, length = found
            matches[entry].append((leaf, length))
            for eid in path:
                traversed.setdefault(eid, set()).add(entry)
        labels = {eid: set(s) for eid, s in traversed.items()}
        for entry in entries:
            for eid in g.adj[entry]:
                labels.setdefault(eid, set()).add(entry)
        return matches, traversed, labels

    def split_overlaps(self, g: SkeletonGraph, labels: dict[int, set[int]],
                       entries: set[int]) -> bool:
        """Duplicate hidden leaves and split 4-neighbour overlaps; True when the graph changed."""
        changed = False
        for node in list(g.pos):
            if node in entries or node not in g.pos:
                continue
            incident = list(g.adj[node])
            if len(incident) not in (2, 3, 4) or any(e not in labels for e in incident):
                continue
            single = [next(iter(labels[e])) for e in incident if len(labels[e]) == 1]
            groups: list[list[int]] = []
            if len(single) == len(incident) and len(set(single)) >= 2:
                by_label: dict[int, list[int]] = {}
                for e in incident:
                    by_label.setdefault(next(iter(labels[e])), []).append(e)
                groups = list(by_label.values())
            elif len(incident) == 4:
                groups = self._straight_pairs(g, node, incident)
            if len(groups) < 2:
                continue
            self.hidden.append((float(g.pos[node][0]), float(g.pos[node][1])))
            self.split_nodes.add(node)
            for group in groups[1:]:
                copy = g.add_node(g.pos[node].copy())
                self.split_nodes.add(copy)
                for eid in group:
                    e = g.edges[eid]
                    other, path = e.other(node), e.path_from(node)
                    g.remove_edge(eid)
                    g.add_edge(copy, other, path)
            changed = True
        return changed

    def _straight_pairs(self, g: SkeletonGraph, node: int, incident: list[int]
                        ) -> list[list[int]]:
        """Two pairs of edges that continue each other best (a crossing)."""
        d = {e: _tangent(g.edges[e].path_from(node), self.window) for e in incident}
        a = incident[0]
        partner = min(incident[1:], key=lambda e: float(d[a] @ d[e]))
        rest = [e for e in incident[1:] if e != partner]
        return [[a, partner], rest]

    @staticmethod
    def _own_distances(g: SkeletonGraph, entry: int, labels: dict[int, set[int]],
                       entries: set[int]) -> tuple[dict[int, float], dict[int, int | None]]:
        """Shortest path lengths from an entry (and each node's edge towards it), not
        crossing edges labelled with other entries nor passing through other entries."""
        dist, parent = {entry: 0.0}, {entry: None}
        heap = [(0.0, entry)]
        while heap:
            d, n = heapq.heappop(heap)
            if d > dist.get(n, np.inf) or (n != entry and n in entries):
                continue
            for eid in g.adj[n]:
                if labels.get(eid, {entry}) - {entry}:
                    continue
                m = g.edges[eid].other(n)
                nd = d + g.edges[eid].length
                if nd < dist.get(m, np.inf):
                    dist[m], parent[m] = nd, eid
                    heapq.heappush(heap, (nd, m))
        return dist, parent

    def furthest(self, g: SkeletonGraph, entry: int, labels: dict[int, set[int]],
                 entries: set[int]) -> tuple[int, float] | None:
        """The node furthest (along the graph) from an entry, not crossing edges of other
        entries; another entry only if nothing else is reachable."""
        dist, _ = self._own_distances(g, entry, labels, entries)
        others = {n: d for n, d in dist.items() if n != entry and n not in entries}
        if not others:
            others = {n: d for n, d in dist.items() if n != entry}
        if not others:
            return None
        node = max(others, key=others.get)
        return node, others[node]

    def loop_tips(self, g: SkeletonGraph, entry: int, labels: dict[int, set[int]],
                  entries: set[int], tips: list[tuple[int, float]]) -> list[tuple[int, float]]:
        """Jaws that meet at the front: the mask has a hole between them, so the skeleton
        closes a cycle and one jaw's tip has no leaf. For each cycle of this entry's tool
        (longer than twice the local half-width, no edge of another entry) the point half
        way round it from its base is a tip candidate, unless an existing tip is within a
        half-width of it. Returns new (node, path length) pairs (the nodes are added to g)."""
        dist, parent = self._own_distances(g, entry, labels, entries)
        tree = {eid for eid in parent.values() if eid is not None}
        owner = self._nearest_entry(g, entries)
        found: list[tuple[int, float]] = []
        taken = [np.asarray(g.pos[n], float) for n, _ in tips]
        for eid, e in list(g.edges.items()):
            if eid in tree or e.u == e.v or e.u not in dist or e.v not in dist \
                    or labels.get(eid, {entry}) - {entry}:
                continue
            base = self._common_ancestor(g, parent, e.u, e.v)
            tree_edges = self._tree_path(g, parent, e.u, base) + self._tree_path(
                g, parent, e.v, base)
            nodes = {e.u, e.v, *(n for i in tree_edges for n in (g.edges[i].u, g.edges[i].v))}
            if any(owner.get(n) != entry for n in nodes - {entry}) or nodes & self.split_nodes:
                continue  # two tools that touch or cross enclose the hole: not a jaw
            cycle = dist[e.u] + dist[e.v] + e.length - 2.0 * dist[base]
            t = 0.5 * (dist[e.v] + e.length - dist[e.u])  # arc length from u to the antipode
            path = e.path_from(e.u)
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0),
                                                                  axis=1))])
            k = int(np.clip(np.searchsorted(arc, t), 0, len(path) - 1))
            point = np.asarray(path[k], float)
            if cycle < self.params.min_jaw_cycle_half_widths * self.hw(point):
                continue
            if any(np.linalg.norm(point - q) <= self.hw(point) for q in taken):
                continue
            # Open jaws: half way round, the mask is a jaw's thin tip. A window in a closed
            # jaw (a fenestrated grasper): there it is the tool's solid front, wider than the
            # frame around the hole.
            ring = np.concatenate([path, *(g.edges[i].path for i in tree_edges)])
            if self.hw(point) > np.median([self.hw(q) for q in ring]):
                continue
            node = g.add_node(point)
            found.append((node, dist[e.u] + t))
            taken.append(point)
        return found

    def mark_loop_end(self, g: SkeletonGraph, node: int) -> None:
        """A tip at the far junction of a loop (all its edges go back to one node): it
        is refined outwards, away from that node, like the far end of a self-loop."""
        others = {g.edges[eid].other(node) for eid in g.adj[node]}
        if g.degree(node) >= 2 and len(others) == 1 and node not in self.outward:
            d = g.pos[node] - g.pos[others.pop()]
            self.outward[node] = d / max(np.linalg.norm(d), 1e-9)

    @staticmethod
    def _nearest_entry(g: SkeletonGraph, entries: set[int]) -> dict[int, int]:
        """Each node's nearest entry along the graph."""
        dist = {e: 0.0 for e in entries}
        owner = {e: e for e in entries}
        heap = [(0.0, e, e) for e in entries]
        heapq.heapify(heap)
        while heap:
            d, n, src = heapq.heappop(heap)
            if d > dist.get(n, np.inf):
                continue
            for eid in g.adj[n]:
                m = g.edges[eid].other(n)
                nd = d + g.edges[eid].length
                if nd < dist.get(m, np.inf):
                    dist[m], owner[m] = nd, src
                    heapq.heappush(heap, (nd, m, src))
        return owner

    @staticmethod
    def _tree_path(g: SkeletonGraph, parent: dict, node: int, base: int) -> list[int]:
        """Edge ids of the shortest-path tree from node up to its ancestor base."""
        out = []
        while node != base:
            out.append(parent[node])
            node = g.edges[parent[node]].other(node)
        return out

    @staticmethod
    def _common_ancestor(g: SkeletonGraph, parent: dict, a: int, b: int) -> int:
        def chain(n):
            out = [n]
            while parent[n] is not None:
                n = g.edges[parent[n]].other(n)
                out.append(n)
            return out
        seen = set(chain(a))
        return next(n for n in chain(b) if n in seen)

    # -- tips ---------------------------------------------------------------------------------

    def refine_tip(self, g: SkeletonGraph, leaf: int) -> tuple[float, float]:
        """The skeleton ends inside the tool: go on along its direction to the mask's edge
        (for a leaf, along its edge; for the far end of a loop, away from the loop's base).
        Split nodes and junctions stay where they are (the tip lies on the other tool),
        but for a bridge's corners (split_bridges), which go on along their shaft for up to
        bridge_corner_reach_half_widths, until the other tool's part of the bridge is nearer
        than the corner."""
        prm = self.params
        p = g.pos[leaf]
        direction = None
        if leaf in self.outward:
            direction = self.outward[leaf]
        elif leaf not in self.split_nodes and g.degree(leaf) == 1:
            path = g.edges[g.adj[leaf][0]].path_from(leaf)
            hooked = self._hook(path)
            if hooked is not None:
                p, direction = hooked
            else:
                # the tool's direction over a few widths: the last pixels of a skeleton often
                # hook
                window = max(self.window,
                             int(round(prm.tip_direction_half_widths * self.hw(p))))
                direction = -_tangent(path, window)
        if direction is not None:
            other = self.beyond_corner.get(leaf)
            reach = (prm.tip_reach_half_widths * self.hw(p) + prm.tip_reach_extra_px
                     if other is None else prm.bridge_corner_reach_half_widths * self.hw(p))
            step_px = prm.tip_walk_step_px
            steps = np.arange(prm.tip_walk_start_px, reach, step_px)
            for step in steps:
                q = p + step * direction
                x, y = int(round(q[0])), int(round(q[1]))
                if not (0 <= x < self.w and 0 <= y < self.h) or not self.mask[y, x] or (
                        other is not None
                        and float(np.min(np.linalg.norm(other - q, axis=1))) < step):
                    # the last step inside the mask (and nearer its corner than the other
                    # tool's part)
                    p = p + (step - step_px) * direction
                    break
            else:
                if steps.size:  # (a reach shorter than the first step: no walk)
                    p = p + (reach - step_px) * direction
        x = float(np.clip(p[0], 0, self.w - 1))
        y = float(np.clip(p[1], 0, self.h - 1))
        return x, y

    def split_notched_end(self, g: SkeletonGraph, leaf: int, tip: tuple[float, float],
                          others: np.ndarray) -> list[tuple[float, float]] | None:
        """Open jaws too short for the skeleton to branch (a few pixels at the localization
        size): the tool's end is one prong with a notch in it. The mask near the tip (within
        three widths of the tool there) is searched for a convexity defect that opens
        forward, deeper than half the local half-width; the two sides' furthest points along
        the tool are the jaws' tips, when they lie between one and two and a half half-widths
        apart (further apart is another tool touching this one's end). None when there is
        no such notch, or when `others` (skeleton points (N, 2) of the other instruments)
        come near: the notch is where two tools meet. (The numbers are LocalizerParams'
        notch_* and jaw-tip fields.)"""
        prm = self.params
        if leaf in self.split_nodes or g.degree(leaf) != 1:
            return None
        path = g.edges[g.adj[leaf][0]].path_from(leaf)
        if len(path) < 4:
            return None
        p = np.asarray(tip, float)
        near = np.round(path[: max(2, int(round(prm.notch_width_search_half_widths
                                                 * self.hw(path[0]))))]).astype(int)
        width = max(1.0, float(self.half_width[np.clip(near[:, 1], 0, self.h - 1),
                                                np.clip(near[:, 0], 0, self.w - 1)].max()))
        # the tool's axis, from the skeleton well behind the end (near the end it bends into
        # the prong it reached)
        back = path[min(len(path) - 1, max(prm.notch_axis_back_min_px,
                                           int(round(prm.notch_axis_back_half_widths * width))))]
        direction = p - np.asarray(back, float)
        norm = np.linalg.norm(direction)
        if norm < 1e-6:
            return None
        direction /= norm
        r = prm.notch_search_radius_half_widths * width
        if len(others) and float(np.min(np.hypot(*(others - p).T))) <= r + width:
            return None
        x0, y0 = int(max(0, np.floor(p[0] - r))), int(max(0, np.floor(p[1] - r)))
        x1, y1 = int(min(self.w, np.ceil(p[0] + r) + 1)), int(min(self.h, np.ceil(p[1] + r) + 1))
        local = np.zeros((y1 - y0, x1 - x0), np.uint8)
        yy, xx = np.ogrid[y0:y1, x0:x1]
        local[((xx - p[0]) ** 2 + (yy - p[1]) ** 2 <= r * r) & self.mask[y0:y1, x0:x1]] = 1
        contours, _ = cv2.findContours(local, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return None
        contour = max(contours, key=cv2.contourArea)
        if len(contour) < 8:
            return None
        hull = cv2.convexHull(contour, returnPoints=False)
        try:
            defects = cv2.convexityDefects(contour, hull)
        except cv2.error:  # a self-intersecting outline
            return None
        if defects is None:
            return None
        pts = contour.reshape(-1, 2).astype(float) + [x0, y0]
        along = (pts - p) @ direction
        best = None
        for start, end, far, depth in defects.reshape(-1, 4):
            depth = depth / 256.0  # OpenCV's fixed point (8 fractional bits)
            if depth < max(prm.min_notch_depth_px, prm.min_notch_depth_half_widths * width):
                continue
            # the notch opens forward: both its mouth's corners lie ahead of its bottom
            if min(along[start], along[end]) < along[far] + prm.notch_mouth_ahead_depths * depth:
                continue
            if best is None or depth > best[3]:
                best = (int(start), int(end), int(far), depth)
        if best is None:
            return None
        start, end, far, depth = best
        n = len(pts)  # the outline runs start -> far -> end
        side_a = [(start + k) % n for k in range(((far - start) % n) + 1)]
        side_b = [(far + k) % n for k in range(((end - far) % n) + 1)]
        tips = []
        for side in (side_a, side_b):  # each prong's furthest point along the tool
            k = max(side, key=lambda i: along[i])
            tips.append((float(pts[k][0]), float(pts[k][1])))
        # short jaws are as far apart as the tool is wide, give or take: wider is another
        # tool touching this one's end
        if not width <= np.hypot(tips[0][0] - tips[1][0], tips[0][1] - tips[1][1]) \
                <= prm.max_jaw_tip_gap_half_widths * width:
            return None
        return tips

    def _hook(self, path: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """A skeleton that bends back at the tool's end (a hook, a U-shaped clip applier):
        the tool's extreme point along its last edge's chord (path runs from the leaf),
        and that direction, when it lies more than half a half-width beyond the leaf; else
        None."""
        prm = self.params
        leaf = np.asarray(path[0], float)
        if len(path) < 3 or \
                np.linalg.norm(path[-1] - leaf) < prm.min_hook_edge_half_widths * self.hw(leaf):
            return None
        axis = leaf - np.asarray(path[-1], float)
        axis /= np.linalg.norm(axis)
        along = (np.asarray(path, float) - leaf) @ axis
        k = int(np.argmax(along))
        if along[k] <= prm.min_hook_overshoot_half_widths * self.hw(leaf):
            return None
        return np.asarray(path[k], float), axis

    def part_labels(self) -> np.ndarray:
        """The cleaned mask's 8-connected parts (0: not tool), made once (after
        clean_mask)."""
        if self._parts is None:
            self._parts = cv2.connectedComponents(self.mask.astype(np.uint8),
                                                  connectivity=8)[1]
        return self._parts

    def part_at(self, p: np.ndarray) -> int:
        """The label of the mask's part at (or nearest to) a point (0: an empty mask)."""
        ys, xs = np.nonzero(self.mask)
        if not xs.size:
            return 0
        k = int(np.argmin((xs - float(p[0])) ** 2 + (ys - float(p[1])) ** 2))
        return int(self.part_labels()[ys[k], xs[k]])

    def entering_tip(self, entry: np.ndarray) -> tuple[tuple[float, float], float] | None:
        """The tip of a tool that only enters the view (its skeleton ends in the entry
        zone): the innermost pixel (farthest from the content border) of the mask's part at
        `entry`, and that distance (px); None when the part reaches no further in than a
        speck's radius (a rim of noise, not a tool) or further than
        entering_max_depth_radius_fraction of the radius (a region, not a jaw's end)."""
        label = self.part_at(entry)
        if not label:
            return None
        depth = np.where(self.part_labels() == label, self.dist_border, -1.0)
        deepest = float(depth.max())
        prm = self.params
        if not (prm.speck_radius_fraction * self.radius <= deepest
                <= prm.entering_max_depth_radius_fraction * self.radius):
            return None
        ys, xs = np.nonzero(depth >= deepest - 0.5)  # a flat front: its middle
        return (float(xs.mean()), float(ys.mean())), deepest

    def beside_a_tool(self, entry: np.ndarray, tools: list[np.ndarray]) -> bool:
        """Whether the mask's part at `entry` lies within entering_gap_half_widths of another
        tool's part (at that tool's entry half-width): a piece of that tool's shaft the
        segmenter broke off at the rim, not a tool of its own."""
        label = self.part_at(entry)
        if not label:
            return False
        labels = self.part_labels()
        piece = labels == label
        for t in tools:
            other = self.part_at(t)
            if other in (0, label):
                continue
            away = cv2.distanceTransform((labels != other).astype(np.uint8), cv2.DIST_L2, 3)
            if float(away[piece].min()) <= self.params.entering_gap_half_widths * self.hw(t):
                return True
        return False

    def sides(self, entries: list[tuple[float, float]]) -> list[str]:
        """Left/right from the entry points (the paper's rule)."""
        if len(entries) == 2:
            mid = 0.5 * (entries[0][0] + entries[1][0])
            if entries[0][0] == entries[1][0]:
                return ["left", "right"] if entries[0][1] > entries[1][1] else ["right", "left"]
            return ["left" if x < mid else "right" for x, _ in entries]
        cx = self.w / 2.0
        return ["left" if x < cx else "right" for x, _ in entries]


def localize_detailed(mask: np.ndarray, content: np.ndarray | None = None,
                      max_instruments: int = 2, max_tips: int = 2,
                      params: LocalizerParams = DEFAULT_PARAMS) -> Localization:
    """localize() with the intermediate results; see localize for the arguments."""
    m = np.asarray(mask)
    if m.ndim == 3:
        m = m.max(axis=2)
    if m.ndim != 2 or min(m.shape) < 1:
        raise ValueError(f"mask must be a 2D array, got shape {np.shape(mask)}")
    m = m > 0
    c = np.ones_like(m) if content is None else np.asarray(content).astype(bool)
    if c.shape != m.shape:
        raise ValueError(f"content shape {c.shape} differs from mask shape {m.shape}")
    if max_instruments < 1 or max_tips < 1:
        raise ValueError("max_instruments and max_tips must be >= 1")
    parts = _mask_parts(m & c)
    # the content's area in specks (at least one)
    limit = params.noise_parts_per_speck * max(1.0, float(c.sum()) / (np.pi * (
        params.speck_radius_fraction * max(float(np.sqrt(c.sum() / np.pi)), 1.0)) ** 2))
    if parts > limit:
        # Noise, not tools: a segmenter's mask has a few regions and holes, at any size;
        # a noise mask has thousands, and its skeleton graph takes seconds to traverse.
        empty = np.zeros_like(m)
        return Localization([], m & c, empty, build_graph(empty), [], empty, [],
                            f"noise: {parts} regions and holes (more than {limit:.0f})")
    pipe = _Pipeline(m, c, max_instruments, max_tips, params)
    pipe.clean_mask()
    skeleton = skeletonize_mask(pipe.mask) if pipe.mask.any() else np.zeros_like(m)
    g = build_graph(skeleton)
    zone = pipe.entry_zone()
    entries = pipe.collapse_entries(g, zone)
    pipe.prune_unreachable(g, entries)
    entry_set = set(entries)
    pipe.simplify(g, entry_set)
    pipe.split_bridges(g, entry_set)
    matches, traversed, labels = pipe.match(g, entry_set)
    for _ in range(params.max_split_rounds):  # split hidden leaves / overlaps, match again
        if not pipe.split_overlaps(g, labels, entry_set):
            break
        matches, traversed, labels = pipe.match(g, entry_set)

    has_cycle = g.has_cycle()
    found = []
    entering: dict[int, tuple[tuple[float, float], float]] = {}  # entry -> (tip, depth px)
    for entry in entries:
        tips = sorted(matches[entry], key=lambda t: -t[1])
        far = pipe.furthest(g, entry, traversed, entry_set)
        if not tips:
            if far is None:
                # nothing of the skeleton beyond the entry zone: a tool just entering the view
                # (a jaw's end at the rim) has its tip at its part's innermost pixel
                tip = pipe.entering_tip(g.pos[entry]) if params.entering_tips else None
                if tip is not None:
                    entering[entry] = tip
                    found.append((entry, [(-1, tip[1])]))  # -1: no graph node
                continue
            tips = [far]
        elif far is not None and far[0] not in {leaf for leaf, _ in tips} \
                and far[1] > tips[0][1] + pipe.hw(g.pos[far[0]]):
            # A node beyond every leaf: the far end of a loop (a hollow tool end, a hole in
            # the mask), where the skeleton has no leaf.
            tips = [far, *tips]
        if far is not None and tips and tips[0][0] == far[0]:
            pipe.mark_loop_end(g, far[0])
        if 0 < len(tips) < max_tips and all(g.degree(n) == 1 for n, _ in tips) \
                and has_cycle:
            # a jaw without a leaf beside the found one: the other side of a loop
            extra = pipe.loop_tips(g, entry, traversed, entry_set, tips)
            tips = [*tips, *sorted(extra, key=lambda t: -t[1])]
        found.append((entry, tips))
    # An entry that is only another entry's far end (a tool touching the border twice): keep
    # the wider contact as the entry.
    kept = []
    for entry, tips in found:
        if len(tips) == 1 and tips[0][0] in entry_set:
            other = tips[0][0]
            if pipe.hw(g.pos[entry]) < pipe.hw(g.pos[other]) or (
                    pipe.hw(g.pos[entry]) == pipe.hw(g.pos[other]) and entry > other):
                continue
        # A second tip far behind the first (its path < 70 % of the first's) is a spur, not
        # a jaw.
        tips = [tips[0]] + [tp for tp in tips[1:]
                            if tp[1] >= params.min_second_tip_path_fraction * tips[0][1]]
        kept.append((entry, tips[: max_tips]))
    # a part that only enters the view beside another tool is a piece of it
    tools = [g.pos[e] for e, _ in kept if e not in entering]
    kept = [(e, tips) for e, tips in kept
            if e not in entering or not pipe.beside_a_tool(g.pos[e], tools)]
    # the longest chains first; a tool only entering the view (its depth is no chain) last
    kept.sort(key=lambda et: (et[0] in entering, -et[1][0][1]))
    kept = kept[: max_instruments]
    points = [(float(g.pos[e][0]), float(g.pos[e][1])) for e, _ in kept]
    sides = pipe.sides(points)
    instruments = []
    for (entry, tips), side, point in zip(kept, sides, points, strict=True):
        if entry in entering:
            instruments.append(Instrument(side, point, [entering[entry][0]],
                                          entering[entry][1]))
            continue
        tip_xy = [pipe.refine_tip(g, leaf) for leaf, _ in tips]
        if len(tip_xy) == 1 and max_tips >= 2:
            others = [g.edges[eid].path for eid, owners in traversed.items()
                      if eid in g.edges and owners - {entry}]
            others = np.concatenate(others) if others else np.zeros((0, 2))
            tip_xy = pipe.split_notched_end(g, tips[0][0], tip_xy[0], others) or tip_xy
        instruments.append(Instrument(side, point, tip_xy, float(tips[0][1])))
    instruments.sort(key=lambda i: i.side)
    return Localization(instruments, pipe.mask, skeleton, g, [e for e, _ in kept], zone,
                        pipe.hidden)
