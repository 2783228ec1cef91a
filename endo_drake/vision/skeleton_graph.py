"""Pixel skeleton -> graph (the role of sknw in the paper), in numpy and plain Python.

Skeleton pixels with one 8-neighbour are end nodes, with three or more are junction pixels;
touching junction pixels form one node. Edges are the chains of two-neighbour pixels between
nodes, kept as pixel paths (x, y) from one node to the other. A closed loop without nodes gets
one node so that it is still a graph. Points are (x, y) = (column, row).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from skimage.morphology import skeletonize

__all__ = ["Edge", "SkeletonGraph", "build_graph", "skeletonize_mask"]

_OFFSETS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def skeletonize_mask(mask: np.ndarray) -> np.ndarray:
    """Lee (1994) thinning of a binary mask, bool.

    Thinned one 8-connected region at a time, each within its bounding box and a 1 px margin:
    the same skeleton as of the whole mask (thinning looks at 3x3 neighbourhoods, which never
    hold two regions, in the same raster order) at a fraction of the pixels (1.4 of 1.8 ms
    saved for two tools at 256x256)."""
    m = np.asarray(mask, dtype=bool)
    out = np.zeros(m.shape, bool)
    if m.ndim != 2 or not m.any():
        return skeletonize(m, method="lee").astype(bool) if m.ndim != 2 else out
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
    h, w = m.shape
    for i in range(1, n):
        x, y, bw, bh = (int(v) for v in stats[i, :4])
        x0, y0, x1, y1 = max(0, x - 1), max(0, y - 1), min(w, x + bw + 1), min(h, y + bh + 1)
        region = np.pad(labels[y0:y1, x0:x1] == i, 1)
        thin = skeletonize(region, method="lee")[1:-1, 1:-1].astype(bool)
        out[y0:y1, x0:x1] |= thin
    return out


@dataclasses.dataclass
class Edge:
    """An undirected edge: node ids u, v and the pixel path from u to v, (n, 2) (x, y)."""

    u: int
    v: int
    path: np.ndarray
    length: float = dataclasses.field(init=False)  # of the pixel path, px

    def __post_init__(self) -> None:
        self.length = (float(np.sum(np.linalg.norm(np.diff(self.path, axis=0), axis=1)))
                       if len(self.path) >= 2 else 0.0)

    def other(self, node: int) -> int:
        """The node at the other end."""
        return self.v if node == self.u else self.u

    def path_from(self, node: int) -> np.ndarray:
        """The path starting at `node`."""
        return self.path if node == self.u else self.path[::-1]


@dataclasses.dataclass
class SkeletonGraph:
    """Nodes (id -> position (x, y), float) and edges (id -> Edge); multi-edges allowed."""

    pos: dict[int, np.ndarray]
    edges: dict[int, Edge]
    adj: dict[int, list[int]]  # node -> edge ids

    def degree(self, node: int) -> int:
        """Number of edge ends at the node (a self-loop counts twice)."""
        return sum(2 if self.edges[e].u == self.edges[e].v else 1 for e in self.adj[node])

    def neighbours(self, node: int) -> list[int]:
        """Nodes at the other end of each incident edge."""
        return [self.edges[e].other(node) for e in self.adj[node]]

    def add_node(self, p: np.ndarray) -> int:
        """A new node at p; returns its id."""
        nid = max(self.pos, default=-1) + 1
        self.pos[nid] = np.asarray(p, dtype=float)
        self.adj[nid] = []
        return nid

    def add_edge(self, u: int, v: int, path: np.ndarray) -> int:
        """A new edge u-v with its pixel path (from u to v); returns its id."""
        eid = max(self.edges, default=-1) + 1
        self.edges[eid] = Edge(u, v, np.asarray(path, dtype=float))
        self.adj[u].append(eid)
        if v != u:
            self.adj[v].append(eid)
        return eid

    def remove_edge(self, eid: int) -> None:
        """Delete an edge."""
        e = self.edges.pop(eid)
        self.adj[e.u].remove(eid)
        if e.v != e.u:
            self.adj[e.v].remove(eid)

    def remove_node(self, node: int) -> None:
        """Delete a node and its edges."""
        for eid in list(self.adj[node]):
            self.remove_edge(eid)
        del self.adj[node]
        del self.pos[node]

    def has_cycle(self) -> bool:
        """Whether any edge closes a cycle (a self-loop, parallel edges, a ring)."""
        root = {n: n for n in self.pos}

        def find(n: int) -> int:
            while root[n] != n:
                root[n] = root[root[n]]
                n = root[n]
            return n
        for e in self.edges.values():
            a, b = find(e.u), find(e.v)
            if a == b:
                return True
            root[a] = b
        return False

    def reachable(self, starts: list[int] | set[int]) -> set[int]:
        """The nodes connected to any of `starts` (depth-first search)."""
        seen, stack = set(starts), list(starts)
        while stack:
            n = stack.pop()
            for m in self.neighbours(n):
                if m not in seen:
                    seen.add(m)
                    stack.append(m)
        return seen


def build_graph(skeleton: np.ndarray) -> SkeletonGraph:
    """The graph of a one-pixel-wide skeleton (bool array)."""
    sk = np.pad(np.asarray(skeleton, dtype=bool), 1).astype(np.uint8)
    h, w = sk.shape
    count = cv2.filter2D(sk, -1, np.ones((3, 3), np.float32), borderType=cv2.BORDER_CONSTANT)
    count = (count.astype(np.int32) - 1) * sk  # neighbours of each skeleton pixel
    is_node = (sk == 1) & (count != 2)
    # Touching node pixels form one node.
    n_lab, labels = cv2.connectedComponents(is_node.astype(np.uint8), connectivity=8)
    graph = SkeletonGraph({}, {}, {})
    flat_lab = labels.ravel()
    ys, xs = np.nonzero(is_node)
    if n_lab > 1:
        lab = labels[ys, xs]
        sums = np.zeros((n_lab, 3))
        np.add.at(sums, lab, np.column_stack([xs - 1, ys - 1, np.ones_like(xs)]))
        for i in range(1, n_lab):
            graph.pos[i - 1] = sums[i, :2] / sums[i, 2]
            graph.adj[i - 1] = []
    flat = sk.ravel()
    steps = [dy * w + dx for dy, dx in _OFFSETS]
    visited = np.zeros(h * w, bool)  # chain pixels already on an edge

    def trace(start_node: int, origin: int, first: int) -> None:
        """Walk a chain of two-neighbour pixels from a node pixel until the next node."""
        path = [origin, first]
        prev, cur = origin, first
        while not flat_lab[cur]:
            visited[cur] = True
            nxt = -1
            for s in steps:
                q = cur + s
                if flat[q] and q != prev and not visited[q]:
                    nxt = q
                    if flat_lab[q]:
                        break  # prefer stepping onto a node
            if nxt < 0:  # a chain that ends without a node (not on a clean skeleton)
                break
            path.append(nxt)
            prev, cur = cur, nxt
        end = int(flat_lab[cur]) - 1 if flat_lab[cur] else graph.add_node(_to_xy([cur], w)[0])
        if end == start_node and len(path) <= 3:
            return  # a pixel between two pixels of one node
        graph.add_edge(start_node, end, _to_xy(path, w))

    for y, x in zip(ys, xs, strict=True):
        p = y * w + x
        node = int(flat_lab[p]) - 1
        for s in steps:
            q = p + s
            if flat[q] and not flat_lab[q] and not visited[q]:
                trace(node, p, q)
    # Loops with no node at all.
    rest = (sk == 1) & ~is_node
    rest.ravel()[visited] = False
    while rest.any():
        yy, xx = np.argwhere(rest)[0]
        p = yy * w + xx
        node = graph.add_node(np.array([xx - 1, yy - 1], float))
        flat_lab[p] = node + 1  # the loop closes on this pixel
        rest[yy, xx] = False
        for s in steps:
            q = p + s
            if flat[q] and not visited[q] and not flat_lab[q]:
                trace(node, p, q)
                break
        rest.ravel()[visited] = False
    return graph


def _to_xy(indices: list[int], w: int) -> np.ndarray:
    idx = np.asarray(indices)
    return np.column_stack([idx % w - 1, idx // w - 1]).astype(float)
