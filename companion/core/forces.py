"""The IAPF forces and their potentials (DESIGN.md section 3), vectorised over vehicles.

Every force here is minus the gradient of the potential beside it (tests check it by finite
differences). Inputs: q (N, 3) ENU positions [m]; outputs (N, 3) [m/s^2] or (N,) potentials
[m^2/s^2] (the vehicle mass is 1, as in eq. 1).
"""

from __future__ import annotations

import functools

import numpy as np

from companion.core.grid import IntpArray, ObstacleGrid, build_grid, candidate_pairs
from companion.core.types import BoolArray, ControlParams, FloatArray

_TINY = 1e-12


def _norm(x: FloatArray) -> FloatArray:
    out: FloatArray = np.sqrt(np.einsum("...k,...k->...", x, x))
    return out


# --- attraction (eq. 10-11), conic beyond d* ---------------------------------------------


def attraction(q: FloatArray, goal: FloatArray, k_t: float, d_star: float) -> FloatArray:
    """-k_t (q - g) within d* of the goal, else -k_t d* (q - g)/||q - g|| (bounded)."""
    e = q - goal
    s = _norm(e)
    scale = np.minimum(1.0, d_star / np.maximum(s, _TINY)) * -k_t
    out: FloatArray = scale[:, None] * e
    return out


def attraction_potential(q: FloatArray, goal: FloatArray, k_t: float, d_star: float) -> FloatArray:
    """U_a: 1/2 k_t s^2 for s <= d*, else k_t d* (s - d*/2) (C1 at s = d*)."""
    s = _norm(q - goal)
    out: FloatArray = np.where(s <= d_star, 0.5 * k_t * s**2, k_t * d_star * (s - 0.5 * d_star))
    return out


# --- repulsion (eq. 12-13), Khatib on balls, optional bounded GNRON -----------------------


_DENSE_MAX = 256  # up to this many vehicle-ball pairs, plain (N, M) arrays are cheapest


def _gnron(
    fr: FloatArray, ur: FloatArray, e: FloatArray, n: float, s0: float, rows: BoolArray | None
) -> tuple[FloatArray, FloatArray]:
    """Apply sigma(s) = s^n/(s^n + s0^n) to (force, potential) rows; e = q - goal."""
    s = np.maximum(np.sqrt(np.einsum("nk,nk->n", e, e)), _TINY)
    sn, s0n = s**n, s0**n
    sigma = sn / (sn + s0n)
    dsigma = n * s ** (n - 1.0) * s0n / (sn + s0n) ** 2
    if rows is not None:
        sigma = np.where(rows, sigma, 1.0)
        dsigma = np.where(rows, dsigma, 0.0)
    return sigma[:, None] * fr - (ur * dsigma / s)[:, None] * e, sigma * ur


def _repulsion_dense(
    q: FloatArray,
    centers: FloatArray,
    radii: FloatArray,
    k_r: float,
    p_o: float,
    rho_min: float,
    vehicle_radius: float,
    goal: FloatArray | None,
    gnron_n: float,
    gnron_s0: float,
    with_potential: bool,
    gnron_rows: BoolArray | None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``repulsion`` on the full (N, M) pair arrays (small swarms and fields)."""
    n = q.shape[0]
    diff = q[:, None, :] - centers[None, :, :]
    dist = np.sqrt(np.einsum("nmk,nmk->nm", diff, diff))
    rho = dist - (radii + vehicle_radius)
    inr = rho <= p_o
    if not inr.any():
        return np.zeros((n, 3)), np.zeros(n), np.full(n, np.inf)
    rc = np.maximum(rho, rho_min)
    inv = 1.0 / rc - 1.0 / p_o
    f = k_r * inv / (rc * rc)
    coef = np.where(inr, f / np.maximum(dist, _TINY), 0.0)
    fr = np.einsum("nm,nmk->nk", coef, diff)
    clearance = np.where(inr, rho, np.inf).min(axis=1)
    gn = gnron_n > 0.0 and goal is not None
    if not (with_potential or gn):
        return fr, np.zeros(n), clearance
    u = 0.5 * k_r * inv * inv + np.where(rho < rho_min, f * (rho_min - rho), 0.0)
    ur = np.where(inr, u, 0.0).sum(axis=1)
    if gn:
        assert goal is not None
        fr, ur = _gnron(fr, ur, q - goal, gnron_n, gnron_s0, gnron_rows)
    return fr, ur, clearance


def repulsion(
    q: FloatArray,
    centers: FloatArray,
    radii: FloatArray,
    *,
    k_r: float,
    p_o: float,
    rho_min: float,
    vehicle_radius: float,
    goal: FloatArray | None = None,
    gnron_n: float = 0.0,
    gnron_s0: float = 1.0,
    with_potential: bool = True,
    grid: ObstacleGrid | None = None,
    gnron_rows: BoolArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Sum of ball repulsions on each vehicle.

    rho = ||q - c|| - R - r_vehicle (clamped >= rho_min); F = k_r (1/rho - 1/P_o)/rho^2 n_hat
    within P_o. With gnron_n > 0 the potential is multiplied by sigma(s) = s^n/(s^n + s0^n),
    s = ||q - goal||, which adds a pull toward the goal of size U_r sigma'(s); ``gnron_rows``
    (N,) bool limits it to some vehicles (the control law: the leader, and near the target
    the followers whose slots allow it, ``arrival.goal_factor``; a follower sitting on its
    moving slot far out would otherwise lose its obstacle avoidance).
    Returns (force (N, 3), potential (N,) (zeros unless ``with_potential`` or GNRON),
    clearance (N,) = min rho (unclamped) over the balls within P_o, inf when there are none).

    Cost: small problems use plain (N, M) arrays; larger ones take candidate pairs from a
    cell index (companion/core/grid.py) and do exact work on those only; the result does not
    depend on the pruning. ``grid``: an index built for these balls in this order with a cell
    at least ``max(radii) + vehicle_radius + p_o`` (ControlParams holds one); else built here.
    """
    n = q.shape[0]
    force = np.zeros((n, 3))
    pot = np.zeros(n)
    clearance = np.full(n, np.inf)
    m = centers.shape[0]
    if m == 0 or n == 0:
        return force, pot, clearance
    if n * m <= _DENSE_MAX:
        return _repulsion_dense(
            q,
            centers,
            radii,
            k_r,
            p_o,
            rho_min,
            vehicle_radius,
            goal,
            gnron_n,
            gnron_s0,
            with_potential,
            gnron_rows,
        )
    if grid is None:
        grid, order = build_grid(centers, float(radii.max()) + vehicle_radius + p_o)
        centers, radii = centers[order], radii[order]
    rows, cols = candidate_pairs(grid, q)
    # np.take: much faster than fancy indexing for row gathers
    diff = np.take(q, rows, axis=0) - np.take(centers, cols, axis=0)
    dist = np.sqrt(np.einsum("kj,kj->k", diff, diff))
    rho = dist - np.take(radii, cols) - vehicle_radius
    keep = np.flatnonzero(rho <= p_o)
    if keep.size == 0:
        return force, pot, clearance
    if keep.size < rows.size:
        rows, dist, rho = rows[keep], dist[keep], rho[keep]
        diff = np.take(diff, keep, axis=0)
    rc = np.maximum(rho, rho_min)
    inv = 1.0 / rc - 1.0 / p_o
    f = k_r * inv / (rc * rc)
    coef = f / np.maximum(dist, _TINY)
    # rows stay sorted: sum each vehicle's segment
    starts = np.flatnonzero(np.concatenate(([True], rows[1:] != rows[:-1])))
    who = rows[starts]
    fr = np.add.reduceat(coef[:, None] * diff, starts, axis=0)
    clearance[who] = np.minimum.reduceat(rho, starts)
    gn = gnron_n > 0.0 and goal is not None
    if with_potential or gn:
        u = 0.5 * k_r * inv * inv + np.where(rho < rho_min, f * (rho_min - rho), 0.0)
        ur = np.add.reduceat(u, starts)
        if gn:
            assert goal is not None
            e = np.take(q, who, axis=0) - np.take(goal, who, axis=0)
            rows_w = None if gnron_rows is None else np.take(gnron_rows, who)
            fr, ur = _gnron(fr, ur, e, gnron_n, gnron_s0, rows_w)
        pot[who] = ur
    force[who] = fr
    return force, pot, clearance


# --- formation (eq. 5-6) with per-pair desired distances ---------------------------------


def formation(
    q: FloatArray,
    edges: BoolArray,
    d_des: FloatArray,
    k_a: float,
    r_floor: float = 1e-3,
    with_potential: bool = True,
    fade: float | FloatArray = 1.0,
    keep_m: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """F_i = sum_j -k_a (1 - d_ij^2/r^2) (q_i - q_j)/r over the edges (i, j), r = ||q_i - q_j||.

    ``fade`` s in [0, 1) (one for every pair, or (N, N) row i's force from j) with ``keep_m``
    (N, N) (a pair distance r_k <= d_ij; 0 for none) blends each pair's force with its
    short-range part: F = s F_ij + (1 - s) F_k, where
    F_k = k_a d_ij^2 (1/r^2 - 1/r_k^2) (q_i - q_j)/r for r < r_k, else 0 (the push shifted to
    vanish at r_k: continuous, and growing without bound as r -> 0 like the push itself). So
    at s = 0 the pull and the spacing push beyond r_k are gone and the push inside r_k stays.
    The potential is always the unfaded one.

    ``edges`` (N, N) bool must be symmetric with a False diagonal (mask absent vehicles out
    before calling). Returns (force (N, 3), potential per vehicle (N,) = sum_j U_ij with
    U_ij = k_a (r + d^2/r - 2 d) >= 0 (zeros unless ``with_potential``), nearest neighbour
    distance (N,), inf without neighbours).
    """
    diff = q[:, None, :] - q[None, :, :]
    r = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    rs = np.where(edges, np.maximum(r, r_floor), 1.0)
    d2 = d_des * d_des
    inv = 1.0 / rs
    coef = np.where(edges, k_a * (d2 * inv * inv - 1.0) * inv, 0.0)
    if keep_m is not None and bool(np.any(np.asarray(fade) < 1.0)):
        close = edges & (r < keep_m)
        rk = np.where(close, np.maximum(keep_m, r_floor), 1.0)
        short = np.where(close, k_a * d2 * (inv * inv - 1.0 / (rk * rk)) * inv, 0.0)
        coef = fade * coef + (1.0 - fade) * short
    force = np.einsum("ij,ijk->ik", coef, diff)
    if with_potential:
        pot = np.where(edges, k_a * (rs + d2 * inv - 2.0 * d_des), 0.0).sum(axis=1)
    else:
        pot = np.zeros(q.shape[0])
    nearest = np.where(edges, r, np.inf).min(axis=1, initial=np.inf)
    return force, pot, nearest


# --- short-range repulsion between any two vehicles, whatever the graph -------------------


_ALL_PAIRS_MAX = 96  # up to this many vehicles every pair is tested; beyond, a cell index


@functools.lru_cache(maxsize=8)
def _upper_pairs(n: int) -> tuple[IntpArray, IntpArray]:
    i, j = np.triu_indices(n, 1)
    i.setflags(write=False)
    j.setflags(write=False)
    return i, j


def close_pairs(q: FloatArray, within_m: float) -> tuple[IntpArray, IntpArray]:
    """(i, j) with i < j: a superset of the vehicle pairs closer than ``within_m`` (every such
    pair is listed). All pairs for small swarms; else from a cell index over the vehicles."""
    n = q.shape[0]
    if n <= _ALL_PAIRS_MAX:
        return _upper_pairs(n)
    grid, order = build_grid(q, within_m)
    rows, cols = candidate_pairs(grid, q)
    cols = order[cols]
    keep = rows < cols
    return rows[keep], cols[keep]


def avoidance(
    q: FloatArray,
    range_m: FloatArray,
    *,
    k_v: float,
    scan_m: float,
    vehicle_radius: float,
    rho_min: float,
    present: BoolArray | None = None,
    with_potential: bool = True,
    v: FloatArray | None = None,
    brake_m_s2: float = 0.0,
    deaf: BoolArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Khatib repulsion between vehicles: for a pair with range P = ``range_m[i, j]`` > 0,
    rho = r_ij - 2 r_vehicle - b (clamped >= rho_min), F_i = k_v (1/rho - 1/P)/rho^2 (q_i - q_j)/r
    for rho <= P (and -F_i on j). ``range_m`` (N, N) symmetric, 0 on the diagonal (and for a
    pair that should feel nothing); ``scan_m`` >= every 2 r_vehicle + P. Absent vehicles (``present`` False) take no part.

    b = c^2 / (4 a) is the distance two vehicles closing at c = -(v_i - v_j).n_ij need to stop
    when each brakes at a = ``brake_m_s2`` (given with ``v`` (N, 3)): a saturated command
    cannot brake harder, so the barrier is moved out by it (b = 0 at rest or when opening;
    the potential, ``with_potential``, is the one at rest). Pairs are looked at out to
    ``scan_m`` + b_max. ``deaf`` (N, N): where [i, j] is True, i does not feel j (j still
    feels i: i has the right of way).

    Returns (force (N, 3), potential per vehicle (N,) = sum_j U_ij (zeros unless
    ``with_potential``), nearest other present vehicle (N,) [m], exact when it is closer than
    ``scan_m``, else inf or a farther vehicle).
    """
    n = q.shape[0]
    force = np.zeros((n, 3))
    pot = np.zeros(n)
    nearest = np.full(n, np.inf)
    if n < 2:
        return force, pot, nearest
    braking = v is not None and brake_m_s2 > 0.0
    reach = scan_m
    if braking:
        assert v is not None
        speed = float(np.sqrt(np.einsum("ik,ik->i", v, v).max()))
        reach += (2.0 * speed) ** 2 / (4.0 * brake_m_s2)
    i, j = close_pairs(q, reach)
    if present is not None:
        both = present[i] & present[j]
        i, j = i[both], j[both]
    diff = np.take(q, i, axis=0) - np.take(q, j, axis=0)
    r = np.sqrt(np.einsum("kx,kx->k", diff, diff))
    near = np.flatnonzero(r < reach)
    if near.size == 0:
        return force, pot, nearest
    i, j, r, diff = i[near], j[near], r[near], diff[near]
    close = r < scan_m
    np.minimum.at(nearest, i[close], r[close])
    np.minimum.at(nearest, j[close], r[close])
    p_v = range_m[i, j]
    rho = r - 2.0 * vehicle_radius
    if braking:
        assert v is not None
        dv = np.take(v, i, axis=0) - np.take(v, j, axis=0)
        closing = np.maximum(0.0, -np.einsum("kx,kx->k", dv, diff) / np.maximum(r, _TINY))
        rho = rho - closing * closing / (4.0 * brake_m_s2)
    act = (p_v > 0.0) & (rho <= p_v)
    if not act.any():
        return force, pot, nearest
    i, j, r, diff, p_v, rho = i[act], j[act], r[act], diff[act], p_v[act], rho[act]
    rc = np.maximum(rho, rho_min)
    inv = 1.0 / rc - 1.0 / p_v
    f = k_v * inv / (rc * rc)
    fij = (f / np.maximum(r, _TINY))[:, None] * diff
    if deaf is None:
        for x in range(3):
            force[:, x] = np.bincount(i, fij[:, x], n) - np.bincount(j, fij[:, x], n)
    else:
        on_i, on_j = ~deaf[i, j], ~deaf[j, i]
        for x in range(3):
            force[:, x] = np.bincount(i, fij[:, x] * on_i, n) - np.bincount(j, fij[:, x] * on_j, n)
    if with_potential:
        u = 0.5 * k_v * inv * inv + np.where(rho < rho_min, f * (rho_min - rho), 0.0)
        pot = (np.bincount(i, u, n) + np.bincount(j, u, n)).astype(float)
    return force, pot, nearest


# --- saturation --------------------------------------------------------------------------


def saturate(x: FloatArray, limit: float) -> FloatArray:
    """Scale each row so that ||x_i|| <= limit, keeping its direction (never per axis)."""
    n = _norm(x)
    scale = np.minimum(1.0, limit / np.maximum(n, _TINY))
    out: FloatArray = x * scale[:, None]
    return out


def limit_velocity(v: FloatArray, v_max: float, climb: float, descent: float) -> FloatArray:
    """Scale each velocity row (direction kept) so |v| <= v_max, v_z <= climb, -v_z <= descent."""
    vv = np.einsum("ik,ik->i", v, v)
    vz = v[:, 2]
    if (
        vv.max(initial=0.0) <= v_max * v_max
        and vz.max(initial=0.0) <= climb
        and -vz.min(initial=0.0) <= descent
    ):
        return v
    s = np.minimum(1.0, v_max / np.maximum(np.sqrt(vv), _TINY))
    s = np.minimum(s, np.where(vz > climb, climb / np.maximum(vz, _TINY), 1.0))
    s = np.minimum(s, np.where(-vz > descent, descent / np.maximum(-vz, _TINY), 1.0))
    out: FloatArray = v * s[:, None]
    return out


def mission_repulsion(
    p: ControlParams,
    q: FloatArray,
    *,
    goal: FloatArray | None = None,
    with_potential: bool = True,
    gnron_rows: BoolArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``repulsion`` from the mission's balls with its gains (GNRON only where ``goal`` is given)."""
    return repulsion(
        q,
        p.centers_m,
        p.radii_m,
        k_r=p.k_r,
        p_o=p.p_o_m,
        rho_min=p.rho_min_m,
        vehicle_radius=p.vehicle_radius_m,
        goal=goal,
        gnron_n=p.gnron_n,
        gnron_s0=p.gnron_s0_m,
        with_potential=with_potential,
        grid=p.obstacle_grid,
        gnron_rows=gnron_rows,
    )
