"""The lone-vehicle shortest path among ball obstacles in 3-D: the reference a planner's path is
measured against (``path_ratio_vs_shortest``).

A point flies from ``start`` to ``goal`` outside every ball grown by ``inflate_m`` (the vehicle
radius plus a clearance). Two stages, pure numpy:

1. a visibility graph: start, goal and ``samples`` points on each grown ball (a Fibonacci
   lattice on a sphere ``1 / cos(_HALF_SPACING_RAD)`` larger, so neighbouring points see each
   other over the ball), points inside another grown ball dropped; A* over it with the edges
   tested for visibility only when they could improve a node (dense arrays, no edge list).
   Its path is feasible and picks the way round (which side of which ball);
2. an elastic band on that path: resampled finely, each inner point moved to the midpoint of
   its neighbours and pushed back out of the grown balls, until it stops moving. It converges
   to the locally shortest path of the graph's homotopy class, arcs on the true spheres.

Exact to a few 0.1 % (tests/core/test_shortest.py checks closed forms), about 0.1-0.5 s for
100 balls. Not used in the control law: a report metric and a planner benchmark's yardstick.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from companion.core.types import BoolArray, FloatArray

_HALF_SPACING_RAD = 0.3  # half the angle over which lattice neighbours must see (64 points)
_EPS = 1e-9
_BAND_ITERATIONS = 60


@dataclass(frozen=True, slots=True)
class ShortestPath:
    """length_m: the path's length [m]; points_m: (K, 3) the polyline, start to goal [m]."""

    length_m: float
    points_m: FloatArray


@functools.lru_cache(maxsize=4)
def _lattice(n: int) -> FloatArray:
    """(n, 3) unit vectors, a Fibonacci lattice on the sphere."""
    k = np.arange(n, dtype=float) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    out: FloatArray = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    out.setflags(write=False)
    return out


def _blocked(p: FloatArray, q: FloatArray, centres: FloatArray, radii: FloatArray) -> BoolArray:
    """(K,) bool: the segment p -> q[k] passes inside some ball (p (3,), q (K, 3))."""
    if centres.shape[0] == 0 or q.shape[0] == 0:
        return np.zeros(q.shape[0], dtype=bool)
    d = q - p  # (K, 3)
    dd = np.maximum(np.einsum("kx,kx->k", d, d), _EPS)
    w = centres - p  # (M, 3)
    # only balls that can reach the segment: |c - p| - r < |q - p|
    near = np.sqrt(np.einsum("mx,mx->m", w, w)) - radii < math.sqrt(float(dd.max()))
    if not near.any():
        return np.zeros(q.shape[0], dtype=bool)
    w, r = w[near], radii[near]
    t = np.clip((d @ w.T) / dd[:, None], 0.0, 1.0)  # (K, M)
    ww = np.einsum("mx,mx->m", w, w)
    # |w - t d|^2 = ww - 2 t (d.w) + t^2 dd
    dw = d @ w.T
    dist2 = ww[None, :] - 2.0 * t * dw + t * t * dd[:, None]
    out: BoolArray = (dist2 < (r * r)[None, :] * (1.0 - 1e-9)).any(axis=1)
    return out


def _graph_path(
    start: FloatArray,
    goal: FloatArray,
    centres: FloatArray,
    radii: FloatArray,
    samples: int,
    box: tuple[FloatArray, FloatArray],
) -> FloatArray | None:
    """Stage 1: the A* path over the sampled visibility graph, (K, 3), or None.

    A shortest path meets a ball tangentially, so an edge is only tried where it nearly lies in
    the tangent plane of the ball its lattice point sits on, at either end (|n . e| <= _TANGENT
    for unit normal n and edge direction e): that prunes most pairs before the visibility test.
    """
    if not _blocked(start, goal[None], centres, radii)[0]:
        return np.stack([start, goal])
    dirs = _lattice(samples)
    half = _HALF_SPACING_RAD * math.sqrt(64.0 / samples)
    grown = radii / math.cos(half)
    pts = (centres[:, None, :] + grown[:, None, None] * dirs[None]).reshape(-1, 3)
    normals = np.broadcast_to(dirs[None], (len(radii), samples, 3)).reshape(-1, 3)
    diff = pts[:, None, :] - centres[None]
    inside = (np.einsum("kmx,kmx->km", diff, diff) < (radii * radii)[None]).any(axis=1)
    inside |= (pts < box[0]).any(axis=1) | (pts > box[1]).any(axis=1)
    x = np.concatenate([start[None], goal[None], pts[~inside]])
    nrm = np.concatenate([np.zeros((2, 3)), normals[~inside]])
    tangent = math.sin(2.0 * half + 0.1)
    n = x.shape[0]
    g = np.full(n, np.inf)
    g[0] = 0.0
    dgoal = x - goal
    h = np.sqrt(np.einsum("kx,kx->k", dgoal, dgoal))
    parent = np.full(n, -1, dtype=np.int64)
    closed = np.zeros(n, dtype=bool)
    f = np.full(n, np.inf)
    f[0] = h[0]
    while True:
        u = int(np.argmin(f))
        if not math.isfinite(float(f[u])) or u == 1:
            break
        closed[u] = True
        f[u] = np.inf
        du = x - x[u]
        dist = np.sqrt(np.einsum("kx,kx->k", du, du))
        cost = g[u] + dist
        cand = ~closed & (cost < g) & (cost + h < g[1])
        e = du / np.maximum(dist, _EPS)[:, None]
        cand &= np.abs(np.einsum("kx,kx->k", nrm, e)) <= tangent
        cand &= np.abs(e @ nrm[u]) <= tangent
        idx = np.flatnonzero(cand)
        if idx.size == 0:
            continue
        ok = idx[~_blocked(x[u], x[idx], centres, radii)]
        g[ok] = cost[ok]
        f[ok] = cost[ok] + h[ok]
        parent[ok] = u
    if not math.isfinite(float(g[1])):
        return None
    chain = [1]
    while chain[-1] != 0:
        chain.append(int(parent[chain[-1]]))
    path: FloatArray = x[np.array(chain[::-1])]
    return path


def segment_blocked(p: FloatArray, q: FloatArray, centres: FloatArray, radii: FloatArray) -> bool:
    """The segment p -> q (3,) passes inside one of the balls."""
    return bool(_blocked(p, q[None], centres, radii)[0])


def _resample(poly: FloatArray, step_m: float) -> FloatArray:
    """The polyline with points at most ``step_m`` apart (the vertices kept)."""
    out = [poly[:1]]
    for a, b in zip(poly[:-1], poly[1:], strict=True):
        k = max(1, math.ceil(float(np.linalg.norm(b - a)) / step_m))
        s = (np.arange(1, k + 1, dtype=float) / k)[:, None]
        out.append(a + s * (b - a))
    res: FloatArray = np.concatenate(out)
    return res


def _push_out(p: FloatArray, centres: FloatArray, radii: FloatArray) -> FloatArray:
    """Each point inside a ball moved radially onto its surface (two passes for overlaps)."""
    for _ in range(2):
        d = p[:, None, :] - centres[None]
        r = np.sqrt(np.einsum("kmx,kmx->km", d, d))
        inside = r < radii[None]
        if not inside.any():
            break
        # one ball per point per pass: the deepest
        k = np.flatnonzero(inside.any(axis=1))
        m = np.argmax(np.where(inside[k], radii[None] - r[k], -np.inf), axis=1)
        rr = np.maximum(r[k, m], _EPS)
        p = p.copy()
        p[k] = centres[m] + (p[k] - centres[m]) * (radii[m] / rr)[:, None]
    return p


def _band(
    poly: FloatArray,
    centres: FloatArray,
    radii: FloatArray,
    steps_m: tuple[float, ...],
    box: tuple[FloatArray, FloatArray],
) -> FloatArray:
    """Stage 2: the elastic band, coarse to fine (see the module docstring)."""
    if poly.shape[0] <= 2 or centres.shape[0] == 0:
        return poly
    p = poly
    for step in steps_m:
        p = _resample(p, step)
        # the balls the band can touch: within a few steps of the current path
        d = p[:, None, :] - centres[None]
        r = np.sqrt(np.einsum("kmx,kmx->km", d, d)) - radii[None]
        near = r.min(axis=0) < 4.0 * step + 1.0
        c, rad = centres[near], radii[near]
        for _ in range(_BAND_ITERATIONS):
            new = p.copy()
            new[1:-1] = 0.5 * (p[:-2] + p[2:])
            new = np.clip(_push_out(new, c, rad), box[0], box[1])
            new[0], new[-1] = p[0], p[-1]
            move = float(np.abs(new - p).max())
            p = new
            if move < 1e-5 * step:
                break
    return p


def shortest_path(
    start_m: FloatArray,
    goal_m: FloatArray,
    centres_m: FloatArray,
    radii_m: FloatArray,
    *,
    inflate_m: float,
    samples: int = 32,
    refine: bool = True,
    box_m: tuple[FloatArray, FloatArray] | None = None,
) -> ShortestPath | None:
    """The shortest path of a point from ``start_m`` (3,) to ``goal_m`` (3,) outside every ball
        (``centres_m`` (M, 3), ``radii_m`` (M,)) grown by ``inflate_m`` [m]; None when the graph
        finds no way. A grown ball that holds the start or the goal is shrunk to leave it outside
        (a goal near a ball). ``refine=False``: the graph stage only (an upper bound). ``box_m``
    (lower, upper corners (3,) [m]; +-inf allowed): the path stays inside it (a ground, a
    geofence), grown to hold the start and the goal."""
    start = np.asarray(start_m, dtype=float).reshape(3)
    goal = np.asarray(goal_m, dtype=float).reshape(3)
    centres = np.asarray(centres_m, dtype=float).reshape(-1, 3)
    radii = np.asarray(radii_m, dtype=float).reshape(-1) + inflate_m
    for end in (start, goal):
        gap = np.linalg.norm(centres - end, axis=1)
        radii = np.minimum(radii, gap * (1.0 - 1e-6))
    if box_m is None:
        box = (np.full(3, -np.inf), np.full(3, np.inf))
    else:
        lo, hi = (np.asarray(b, dtype=float).reshape(3) for b in box_m)
        box = (np.minimum(lo, np.minimum(start, goal)), np.maximum(hi, np.maximum(start, goal)))
    poly = _graph_path(start, goal, centres, radii, samples, box)
    if poly is None:
        return None
    if refine and poly.shape[0] > 2:
        length = max(float(np.linalg.norm(goal - start)), 1.0)
        fine = min(0.5, length / 400.0)
        poly = _band(poly, centres, radii, (4.0 * fine, fine), box)
    seg = np.diff(poly, axis=0)
    return ShortestPath(float(np.sqrt(np.einsum("kx,kx->k", seg, seg)).sum()), poly)


def shortest_path_length_m(
    start_m: FloatArray,
    goal_m: FloatArray,
    centres_m: FloatArray,
    radii_m: FloatArray,
    *,
    inflate_m: float,
) -> float | None:
    """``shortest_path(...).length_m`` (None when there is no way)."""
    sp = shortest_path(start_m, goal_m, centres_m, radii_m, inflate_m=inflate_m)
    return None if sp is None else sp.length_m
