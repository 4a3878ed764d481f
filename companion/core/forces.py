"""The IAPF forces and their potentials (DESIGN.md section 3), vectorised over vehicles.

Every force here is minus the gradient of the potential beside it (tests check it by finite
differences). Inputs: q (N, 3) ENU positions [m]; outputs (N, 3) [m/s^2] or (N,) potentials
[m^2/s^2] (the vehicle mass is 1, as in eq. 1).
"""

from __future__ import annotations

import numpy as np

from companion.core.types import BoolArray, FloatArray

_TINY = 1e-12


def _norm(x: FloatArray) -> FloatArray:
    return np.sqrt(np.einsum("...k,...k->...", x, x))


# --- attraction (eq. 10-11), conic beyond d* ---------------------------------------------


def attraction(q: FloatArray, goal: FloatArray, k_t: float, d_star: float) -> FloatArray:
    """-k_t (q - g) within d* of the goal, else -k_t d* (q - g)/||q - g|| (bounded)."""
    e = q - goal
    s = _norm(e)
    scale = np.where(s <= d_star, 1.0, d_star / np.maximum(s, _TINY))
    out: FloatArray = -k_t * scale[:, None] * e
    return out


def attraction_potential(q: FloatArray, goal: FloatArray, k_t: float, d_star: float) -> FloatArray:
    """U_a: 1/2 k_t s^2 for s <= d*, else k_t d* (s - d*/2) (C1 at s = d*)."""
    s = _norm(q - goal)
    out: FloatArray = np.where(s <= d_star, 0.5 * k_t * s**2, k_t * d_star * (s - 0.5 * d_star))
    return out


# --- repulsion (eq. 12-13), Khatib on balls, optional bounded GNRON -----------------------


def _khatib(
    rho: FloatArray, k_r: float, p_o: float, rho_min: float
) -> tuple[FloatArray, FloatArray]:
    """(U, -dU/drho) of the clamped Khatib potential; zero beyond P_o, linear below rho_min."""
    rc = np.maximum(rho, rho_min)
    inv = 1.0 / rc - 1.0 / p_o
    f = k_r * inv / rc**2
    u = 0.5 * k_r * inv**2 + np.where(rho < rho_min, f * (rho_min - rho), 0.0)
    inr = rho <= p_o
    return np.where(inr, u, 0.0), np.where(inr, f, 0.0)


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
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Sum of ball repulsions on each vehicle.

    rho = ||q - c|| - R - r_vehicle (clamped >= rho_min); F = k_r (1/rho - 1/P_o)/rho^2 n_hat
    within P_o. With gnron_n > 0 the potential is multiplied by sigma(s) = s^n/(s^n + s0^n),
    s = ||q - goal||, which adds a pull toward the goal of size U_r sigma'(s).
    Returns (force (N, 3), potential (N,), clearance (N,) = min over balls of rho, unclamped).
    """
    n = q.shape[0]
    if centers.shape[0] == 0:
        return np.zeros((n, 3)), np.zeros(n), np.full(n, np.inf)
    diff = q[:, None, :] - centers[None, :, :]
    dist = _norm(diff)
    rho = dist - radii[None, :] - vehicle_radius
    clearance = rho.min(axis=1)
    near = clearance <= p_o
    force = np.zeros((n, 3))
    pot = np.zeros(n)
    if not near.any():
        return force, pot, clearance
    idx = np.flatnonzero(near)
    d_s, rho_s, diff_s = dist[idx], rho[idx], diff[idx]
    u, f = _khatib(rho_s, k_r, p_o, rho_min)
    coef = f / np.maximum(d_s, _TINY)
    fr = np.einsum("nm,nmk->nk", coef, diff_s)
    ur = u.sum(axis=1)
    if gnron_n > 0.0 and goal is not None:
        e = q[idx] - goal[idx]
        s = _norm(e)
        sn, s0n = s**gnron_n, gnron_s0**gnron_n
        sigma = sn / (sn + s0n)
        dsigma = gnron_n * s ** (gnron_n - 1.0) * s0n / (sn + s0n) ** 2
        fr = sigma[:, None] * fr - (ur * dsigma / np.maximum(s, _TINY))[:, None] * e
        ur = sigma * ur
    force[idx] = fr
    pot[idx] = ur
    return force, pot, clearance


# --- formation (eq. 5-6) with per-pair desired distances ---------------------------------


def formation(
    q: FloatArray, edges: BoolArray, d_des: FloatArray, k_a: float, r_floor: float = 1e-3
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """F_i = sum_j -k_a (1 - d_ij^2/r^2) (q_i - q_j)/r over the edges (i, j), r = ||q_i - q_j||.

    ``edges`` (N, N) bool must be symmetric with a False diagonal (mask absent vehicles out
    before calling). Returns (force (N, 3), potential per vehicle (N,) = sum_j U_ij with
    U_ij = k_a (r + d^2/r - 2 d) >= 0, nearest neighbour distance (N,)).
    """
    diff = q[:, None, :] - q[None, :, :]
    r = _norm(diff)
    rs = np.where(edges, np.maximum(r, r_floor), 1.0)
    d2 = d_des**2
    coef = np.where(edges, -k_a * (1.0 - d2 / rs**2) / rs, 0.0)
    force = np.einsum("ij,ijk->ik", coef, diff)
    pot = np.where(edges, k_a * (rs + d2 / rs - 2.0 * d_des), 0.0).sum(axis=1)
    nearest = np.where(edges, r, np.inf).min(axis=1) if q.shape[0] else np.zeros(0)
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
    n = _norm(v)
    vz = v[:, 2]
    s = np.minimum(1.0, v_max / np.maximum(n, _TINY))
    s = np.minimum(s, np.where(vz > climb, climb / np.maximum(vz, _TINY), 1.0))
    s = np.minimum(s, np.where(-vz > descent, descent / np.maximum(-vz, _TINY), 1.0))
    out: FloatArray = v * s[:, None]
    return out
