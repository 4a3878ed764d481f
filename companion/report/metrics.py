"""Summary metrics of a run (DESIGN.md §7), from a sampled trajectory and the scene it flew in.

Everything here is pure numpy on arrays in the mission ENU frame [m, s]. Between two samples a
vehicle is taken to move on the straight segment joining them, so minimum distances and contact
events are computed on segments, not only at the samples: a fast pass through an obstacle between
two 10 Hz samples is still seen. A producer that integrates finer than it samples can also pass
the exact minima it tracked (Trajectory.exact_min_*); the report keeps the smaller value.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.report.trajectory import BoolArray, FloatArray, Trajectory

IntArray = NDArray[np.int64]

# Work on at most this many (interval x vehicle x obstacle) distances at once.
_CHUNK_ELEMENTS = 2_000_000
# At most this many contact events are listed one by one in the summary.
MAX_LISTED_EVENTS = 20


@dataclass(frozen=True, slots=True)
class Scene:
    """What the metrics need to know about the mission, in the mission ENU frame.

    target_m:           (3,) the leader's target [m]
    obstacle_centres_m: (M, 3) ball centres [m]
    obstacle_radii_m:   (M,) ball radii [m]
    vehicle_radius_m:   radius of the ball a vehicle occupies [m] (0 for point masses)
    min_separation_m:   two vehicles closer than this are in contact [m]
    """

    target_m: FloatArray
    obstacle_centres_m: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    obstacle_radii_m: FloatArray = field(default_factory=lambda: np.zeros(0))
    vehicle_radius_m: float = 0.0
    min_separation_m: float = 0.0


@dataclass(frozen=True, slots=True)
class ContactEvent:
    """One contact: a maximal run of sampling intervals in which the pair was in contact."""

    kind: str  # "obstacle" or "vehicle"
    vehicle: int
    other: int  # obstacle index (kind "obstacle") or the other vehicle's index
    start_s: float  # start time of the first interval in contact [s]
    depth_m: float  # deepest penetration over the event, > 0 [m]

    def as_dict(self, vehicle_ids: tuple[str, ...]) -> dict[str, Any]:
        other: int | str = self.other if self.kind == "obstacle" else vehicle_ids[self.other]
        return {
            "kind": self.kind,
            "vehicle": vehicle_ids[self.vehicle],
            "other": other,
            "start_s": round(self.start_s, 3),
            "depth_m": round(self.depth_m, 4),
        }


# ---------------------------------------------------------------- geometry on segments


def segment_point_distance(p0: FloatArray, p1: FloatArray, c: FloatArray) -> FloatArray:
    """Smallest distance from the segments p0->p1 to the points c (all broadcast, last axis 3)."""
    d = p1 - p0
    w = c - p0
    dd = np.sum(d * d, axis=-1)
    s = np.where(dd > 0.0, np.sum(w * d, axis=-1) / np.where(dd > 0.0, dd, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    closest = p0 + s[..., None] * d
    return np.asarray(np.linalg.norm(c - closest, axis=-1), dtype=np.float64)


def _interval_chunks(n_intervals: int, per_interval: int) -> Iterator[slice]:
    step = max(1, _CHUNK_ELEMENTS // max(1, per_interval))
    for a in range(0, n_intervals, step):
        yield slice(a, min(n_intervals, a + step))


def _segments(q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Start and end points of the sampling intervals; one degenerate interval for one sample."""
    if q.shape[0] == 1:
        return q, q
    return q[:-1], q[1:]


@dataclass(slots=True)
class _ContactScan:
    """Running minimum and rising-edge count over time chunks of interval clearances."""

    shape: tuple[int, ...]
    minimum: float = np.inf
    events: int = 0
    listed: list[tuple[int, tuple[int, ...]]] = field(default_factory=list)
    _previous: BoolArray | None = None

    def add(self, first_interval: int, clearance: FloatArray) -> None:
        """clearance: (K, *shape) smallest clearance per interval; < 0 means contact."""
        if clearance.size == 0:
            return
        finite = clearance[np.isfinite(clearance)]
        if finite.size:
            self.minimum = min(self.minimum, float(finite.min()))
        contact = clearance < 0.0
        previous = self._previous if self._previous is not None else np.zeros_like(contact[0])
        rising = contact & ~np.concatenate([previous[None], contact[:-1]], axis=0)
        self.events += int(np.count_nonzero(rising))
        for k, *idx in np.argwhere(rising)[: max(0, MAX_LISTED_EVENTS - len(self.listed))]:
            self.listed.append((first_interval + int(k), tuple(int(i) for i in idx)))
        self._previous = contact[-1]


def _event_depth(clearance: FloatArray, k: int) -> float:
    """Deepest penetration of the contact run that starts at interval k of a (K,) series."""
    run = clearance[k:]
    ends = np.flatnonzero(~(run < 0.0))  # the run ends where contact ends (or data is missing)
    run = run[: ends[0]] if ends.size else run
    return float(-np.min(run)) if run.size else 0.0


def _chunk_boxes(a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(N, 3) lower/upper corners of each vehicle's points over a chunk (NaN rows ignored;
    a vehicle with no data gets an empty box: lo = +inf, hi = -inf)."""
    pts = np.concatenate([a, b], axis=0)
    ok = np.all(np.isfinite(pts), axis=-1)[..., None]
    return np.min(np.where(ok, pts, np.inf), axis=0), np.max(np.where(ok, pts, -np.inf), axis=0)


def _scan_obstacles(q: FloatArray, scene: Scene) -> _ContactScan:
    """Clearances of every vehicle's segments to every ball, chunk by chunk over time.

    Per chunk, a ball farther from a vehicle's bounding box (of that chunk) than both zero and
    the best clearance found so far cannot be in contact nor give the minimum: its exact
    segment distances are skipped (left +inf), which keeps large swarms among many balls cheap.
    """
    n = q.shape[1]
    m = scene.obstacle_radii_m.shape[0]
    scan = _ContactScan(shape=(n, m))
    if m == 0:
        return scan
    p0, p1 = _segments(q)
    centres = scene.obstacle_centres_m
    surface = scene.obstacle_radii_m + scene.vehicle_radius_m
    # an achieved clearance (first sample) bounds the minimum from above
    first = np.linalg.norm(q[0][:, None, :] - centres[None], axis=-1) - surface[None]
    finite = first[np.isfinite(first)]
    bound = float(finite.min()) if finite.size else np.inf
    for sl in _interval_chunks(p0.shape[0], n * m):
        a, b = p0[sl], p1[sl]
        with np.errstate(invalid="ignore"):
            lo, hi = _chunk_boxes(a, b)
            gap = np.maximum(np.maximum(lo[:, None, :] - centres, centres - hi[:, None, :]), 0.0)
            lower = np.linalg.norm(gap, axis=-1) - surface[None]  # (N, M); inf if no data
        need = lower < max(0.0, min(bound, scan.minimum))
        clearance = np.full((a.shape[0], n, m), np.inf)
        vi, oi = np.nonzero(need)
        if vi.size:
            d = segment_point_distance(a[:, vi], b[:, vi], centres[oi][None])
            clearance[:, vi, oi] = d - surface[oi][None]
        scan.add(sl.start, clearance)
    scan.minimum = min(scan.minimum, bound)  # the bound was achieved (pruned pairs may hold it)
    return scan


def _scan_pairs(q: FloatArray, min_separation_m: float) -> tuple[_ContactScan, IntArray]:
    """Pairwise distances minus the minimum separation; pairs (P, 2) with i < j.

    Per chunk, a pair whose bounding boxes are farther apart than both the separation and the
    best distance found so far is skipped (left +inf), as in ``_scan_obstacles``.
    """
    n = q.shape[1]
    pairs = np.array(np.triu_indices(n, k=1), dtype=np.int64).T
    scan = _ContactScan(shape=(pairs.shape[0],))
    if pairs.shape[0] == 0:
        return scan, pairs
    i, j = pairs[:, 0], pairs[:, 1]
    first = np.linalg.norm(q[0, i] - q[0, j], axis=-1) - min_separation_m
    finite = first[np.isfinite(first)]
    bound = float(finite.min()) if finite.size else np.inf
    p0, p1 = _segments(q)
    origin = np.zeros(3)
    for sl in _interval_chunks(p0.shape[0], pairs.shape[0]):
        a, b = p0[sl], p1[sl]
        with np.errstate(invalid="ignore"):
            lo, hi = _chunk_boxes(a, b)
            gap = np.maximum(np.maximum(lo[i] - hi[j], lo[j] - hi[i]), 0.0)
            lower = np.linalg.norm(gap, axis=-1) - min_separation_m  # (P,)
        need = np.flatnonzero(lower < max(0.0, min(bound, scan.minimum)))
        clearance = np.full((a.shape[0], pairs.shape[0]), np.inf)
        if need.size:
            pi, pj = i[need], j[need]
            d = segment_point_distance(a[:, pi] - a[:, pj], b[:, pi] - b[:, pj], origin)
            clearance[:, need] = d - min_separation_m
        scan.add(sl.start, clearance)
    scan.minimum = min(scan.minimum, bound)  # the bound was achieved (pruned pairs may hold it)
    return scan, pairs


# ---------------------------------------------------------------- the metrics


def true_safety(q: FloatArray, scene: Scene) -> dict[str, Any]:
    """Separation and clearance of the true positions ``q`` (T, N, 3), mission ENU [m] (the
    emulator's ``--truth-out``: the companions' samples are their autopilots' estimates, so
    a drifting or noisy estimate can hide a contact from the summary's own keys): the
    smallest vehicle-vehicle distance and obstacle clearance on segments, and the contacts
    (separation below ``min_separation_m``, clearance below 0) counted as in compute_summary."""
    pair_scan, pairs = _scan_pairs(q, scene.min_separation_m)
    obstacle_scan = _scan_obstacles(q, scene)
    min_sep = pair_scan.minimum + scene.min_separation_m if pairs.shape[0] else np.inf
    return {
        "min_separation_m": _nan_to_none(min_sep),
        "min_clearance_m": _nan_to_none(obstacle_scan.minimum),
        "collisions": obstacle_scan.events + pair_scan.events,
        "collisions_obstacle": obstacle_scan.events,
        "collisions_vehicle": pair_scan.events,
    }


def rising_edges(active: BoolArray) -> IntArray:
    """(T, N) flags -> (N,) number of off->on transitions (on at the first sample counts)."""
    if active.shape[0] == 0:
        return np.zeros(active.shape[1:], dtype=np.int64)
    on = active.astype(bool)
    first = on[0].astype(np.int64)
    later = np.asarray(np.count_nonzero(on[1:] & ~on[:-1], axis=0), dtype=np.int64)
    return np.asarray(first + later, dtype=np.int64)


def active_duration_s(t_s: FloatArray, active: BoolArray) -> FloatArray:
    """(N,) time each vehicle had the flag on: interval [t_k, t_k+1) counts if on at t_k [s]."""
    dt = np.diff(t_s)
    return np.asarray(np.sum(active[:-1].astype(np.float64) * dt[:, None], axis=0))


def path_length_m(points: FloatArray) -> float:
    """Length of the polyline through (T, 3) points [m]."""
    if points.shape[0] < 2:
        return 0.0
    return float(np.nansum(np.linalg.norm(np.diff(points, axis=0), axis=-1)))


def first_arrival(t_s: FloatArray, mask: BoolArray, window_s: float) -> float | None:
    """When the first window of ``mask`` (each sample's verdict over the ``window_s`` ending
    there) began, from the first sample [s]; None when no sample arrived."""
    hits = np.flatnonzero(mask)
    if hits.size == 0:
        return None
    return max(0.0, float(t_s[hits[0]] - window_s - t_s[0]))


def _shortest_m(start: FloatArray, scene: Scene) -> float | None:
    """The lone-vehicle shortest path from ``start`` to the target [m]: a point outside every
    ball grown by twice the vehicle radius (its own radius plus as much clearance), None when
    the start is unknown or there is no way (companion.core.shortest)."""
    if not np.all(np.isfinite(start)):
        return None
    from companion.core.shortest import shortest_path_length_m

    return shortest_path_length_m(
        start,
        scene.target_m,
        scene.obstacle_centres_m,
        scene.obstacle_radii_m,
        inflate_m=2.0 * scene.vehicle_radius_m,
    )


def _nan_to_none(x: float) -> float | None:
    return None if not np.isfinite(x) else float(x)


def _nanmax(x: FloatArray) -> float | None:
    """Largest finite value, None if there is none (no warning on all-NaN input)."""
    finite = x[np.isfinite(x)]
    return float(finite.max()) if finite.size else None


def _nanrms(x: FloatArray) -> float | None:
    finite = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(finite**2))) if finite.size else None


def compute_summary(
    trajectory: Trajectory,
    scene: Scene,
    *,
    arrived: BoolArray | None = None,
    window_s: float = 0.0,
) -> dict[str, Any]:
    """The summary metrics; ``arrived`` (T,) is the mission's arrival at every sample, judged
    over the ``window_s`` that ends there (companion.core.arrival.SettleWindow).

    ``reached``: arrived at some sample, so a flight that lands after arriving still counts;
    ``time_to_goal_s`` is when the first such window began.

    Without ``arrived`` the keys ``reached`` and ``time_to_goal_s`` are left out (the caller
    supplies them). See docs/simulate.md for every key's definition and unit.
    """
    tr = trajectory
    q = tr.q_m
    t = tr.t_s
    lead = tr.leader
    ids = tr.vehicle_ids
    followers = [i for i in range(tr.n_vehicles) if i != lead]
    out: dict[str, Any] = {}

    if arrived is not None:
        k = first_arrival(t, np.asarray(arrived, dtype=bool), window_s)
        out["reached"] = k is not None
        out["time_to_goal_s"] = k

    # leader path
    length = path_length_m(q[:, lead])
    straight = float(np.linalg.norm(scene.target_m - q[0, lead]))
    out["path_length_m"] = length
    out["straight_line_m"] = straight
    out["path_length_ratio"] = length / straight if straight > 1e-9 else None
    shortest = _shortest_m(q[0, lead], scene)
    out["shortest_path_m"] = shortest
    out["path_ratio_vs_shortest"] = (
        length / shortest if shortest is not None and shortest > 1e-9 else None
    )
    out["final_distance_to_target_m"] = float(np.linalg.norm(q[-1, lead] - scene.target_m))
    out["final_leader_speed_m_s"] = float(np.linalg.norm(tr.v_m_s[-1, lead]))

    # separation and clearance (on segments), contact events (as true_safety)
    pair_scan, pairs = _scan_pairs(q, scene.min_separation_m)
    obstacle_scan = _scan_obstacles(q, scene)
    min_sep = pair_scan.minimum + scene.min_separation_m if pairs.shape[0] else np.inf
    if tr.exact_min_separation_m is not None:
        min_sep = min(min_sep, tr.exact_min_separation_m)
    min_clear = obstacle_scan.minimum
    if tr.exact_min_clearance_m is not None:
        min_clear = min(min_clear, tr.exact_min_clearance_m)
    out["min_separation_m"] = _nan_to_none(min_sep)
    out["min_clearance_m"] = _nan_to_none(min_clear)
    out["collisions"] = obstacle_scan.events + pair_scan.events
    out["collisions_obstacle"] = obstacle_scan.events
    out["collisions_vehicle"] = pair_scan.events
    p0, p1 = _segments(q)
    events: list[ContactEvent] = []
    for k, (i, o) in obstacle_scan.listed:
        c = segment_point_distance(p0[:, i], p1[:, i], scene.obstacle_centres_m[o])
        clear = c - scene.obstacle_radii_m[o] - scene.vehicle_radius_m
        events.append(ContactEvent("obstacle", i, o, float(t[k]), _event_depth(clear, k)))
    for k, (p,) in pair_scan.listed:
        i, j = int(pairs[p, 0]), int(pairs[p, 1])
        r0, r1 = _segments(q[:, i] - q[:, j])
        sep = segment_point_distance(r0, r1, np.zeros(3)) - scene.min_separation_m
        events.append(ContactEvent("vehicle", i, j, float(t[k]), _event_depth(sep, k)))
    events.sort(key=lambda e: e.start_s)
    out["collision_events"] = [e.as_dict(ids) for e in events[:MAX_LISTED_EVENTS]]

    # formation tracking errors (followers only)
    if followers:
        te = tr.tracking_error_m[:, followers]
        out["max_tracking_error_m"] = _nanmax(te)
        out["rms_tracking_error_m"] = _nanrms(te)
        out["final_tracking_error_m"] = _nanmax(te[-1])
        out["tracking_error_by_vehicle"] = {
            ids[i]: {
                "max_m": _nanmax(tr.tracking_error_m[:, i]),
                "rms_m": _nanrms(tr.tracking_error_m[:, i]),
                "final_m": _nan_to_none(float(tr.tracking_error_m[-1, i])),
            }
            for i in followers
        }
    else:
        out["max_tracking_error_m"] = None
        out["rms_tracking_error_m"] = None
        out["final_tracking_error_m"] = None
        out["tracking_error_by_vehicle"] = {}

    # escape (rotating field) activity
    edges = rising_edges(tr.escape_active)
    durations = active_duration_s(t, tr.escape_active)
    out["escape_activations"] = int(edges.sum())
    out["escape_activations_leader"] = int(edges[lead])
    out["escape_duration_s"] = float(durations.sum())
    out["escape_duration_leader_s"] = float(durations[lead])

    # dynamics and run size
    speed = np.linalg.norm(tr.v_m_s, axis=-1)
    accel = np.linalg.norm(tr.u_m_s2, axis=-1)
    out["max_speed_m_s"] = _nanmax(speed)
    out["max_accel_m_s2"] = _nanmax(accel)
    out["sim_time_s"] = float(t[-1] - t[0]) if t.size else 0.0
    out["n_samples"] = tr.n_samples
    out["n_vehicles"] = tr.n_vehicles
    out["n_obstacles"] = int(scene.obstacle_radii_m.shape[0])
    out["vehicle_ids"] = list(ids)
    out["leader"] = ids[lead]
    return out
