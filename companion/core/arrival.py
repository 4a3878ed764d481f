"""The one arrival rule: every vehicle at rest at its goal, or at the nearest point an obstacle
lets it reach (pure; the simulator, the report and the companions all call ``arrival``).

A vehicle's goal g is the target (leader) or its slot s_i = q_L + R(psi) o_i (follower); its
tolerance is ``goal_radius_m`` or ``slot_tolerance_m``. Strictly in place: ||q - g|| <= tolerance.
The goal is *obstructed* only when an obstacle really prevents it: g lies inside a ball, or the
repulsion at g is larger than the attraction can oppose within the tolerance
(||F_r(g)|| > k_t * tolerance), so no equilibrium lies within the tolerance. Its nearest
reachable point p* is then the equilibrium of attraction to g and repulsion next to g:
k_t (p* - g) is parallel to F_r(p*), so it is found by bisection on the ray from g along
F_r(g), the ray re-aimed at the repulsion there until it stops turning (several balls; inside a
ball the ray points radially out; at a ball's centre it points at the vehicle). The vehicle
counts as in place when it is no farther from g than p* is, within the tolerance
(||q - g|| <= ||p* - g|| + tolerance): as near as the obstacle lets it be, at p* or beside it
where a neighbour or a second ball holds it (on the far side of a ball it is farther). The same
test keeps the escape from firing for it (``held_off``). So the allowance is bounded by the geometry (||p* - g||), never by a force
threshold, and does not depend on how long the vehicle has waited. Every vehicle must also be
slower than ``goal_speed_m_s``. With the leader's GNRON factor the target is never obstructed
for the leader (sigma(0) = 0): the leader must be at the target.

Arrival is judged over time by ``SettleWindow``: each vehicle is in place when, over the last
``tolerances.settle_s``, its mean distance beyond its allowance (``Arrival.excess_m``) is at
most zero and its mean speed at most ``goal_speed_m_s``; the swarm has arrived at the first
moment every vehicle is. A mean, not every sample: an estimate that wanders about as far as the
tolerance (a drifting EKF, gusts) is in place on average, and a streak of every sample would
restart at each crossing and never end (six vehicles with a 2 m drift were each within 0.5 m
two thirds of the time, and never all of them for 2 s). The time to goal is when the first
such window began (as the streak's start was).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.core.forces import attraction, mission_repulsion
from companion.core.types import BoolArray, ControlParams, FloatArray, IntArray

_BISECT = 24  # 2 P_o / 2^24: micrometres
_TURNS = 8  # re-aimings of the ray at the repulsion (several balls)
#: ``goal_factor``'s samples of the ray the goal is pushed along, in units of its length
_RAY_S = np.geomspace(0.0025, 1.0, 32)
_RAY_MARGIN = 0.8  # the attraction beats the weakened push by 1/0.8 at every sample


@dataclass(frozen=True, slots=True)
class Arrival:
    """The verdict for one state (rows of absent vehicles are False / NaN).

    arrived:      the leader and every present follower in place (requires the leader present)
    strict:       the same with no obstructed allowance (every vehicle within its tolerance)
    in_place:     (N,) in place, strictly or at its obstructed goal's reachable point; slow
    obstructed:   (N,) in place only thanks to an obstructed goal (outside its tolerance)
    blocked:      (N,) its goal is obstructed (looked at for the slow vehicles outside their
                  tolerance only)
    residual_m:   (N,) distance to its goal ||q - g|| [m]
    allowed_m:    (N,) ||p* - g|| for blocked goals, else 0 [m]
    reachable_m:  (N, 3) p* for blocked goals (NaN otherwise) [m]
    goal_clearance_m: (N,) obstacle clearance of the goal (minus vehicle radius; inf if no
                  ball within P_o) [m]
    excess_m:     (N,) how far beyond its allowance it is: ||q - g|| - tolerance - allowed_m
                  (<= 0: near enough, whatever its speed; NaN when absent) [m]
    """

    arrived: bool
    strict: bool
    in_place: BoolArray
    obstructed: BoolArray
    blocked: BoolArray
    residual_m: FloatArray
    allowed_m: FloatArray
    reachable_m: FloatArray
    goal_clearance_m: FloatArray
    excess_m: FloatArray


def _rep(
    p: ControlParams, x: FloatArray, goal: FloatArray, lead_rows: BoolArray
) -> tuple[FloatArray, FloatArray]:
    f, _, clear = mission_repulsion(p, x, goal=goal, with_potential=False, gnron_rows=lead_rows)
    return f, clear


def _blocked(
    p: ControlParams, goal: FloatArray, tol_m: FloatArray, lead_rows: BoolArray
) -> tuple[BoolArray, BoolArray, FloatArray, FloatArray, FloatArray]:
    """(blocked (K,), a follower's slot that may carry the GNRON factor (K,), repulsion at the
    goal (K, 3), its norm (K,), goal clearance (K,)).

    A follower's slot that may carry the GNRON factor (``goal_factor``) is never obstructed:
    near the target it gets it, which makes the slot an equilibrium."""
    f0, clear = _rep(p, goal, goal, lead_rows)
    push = np.sqrt(np.einsum("kx,kx->k", f0, f0))
    free = np.zeros(goal.shape[0], dtype=bool)
    rows = np.flatnonzero(~lead_rows)
    if rows.size:
        free[rows] = goal_factor(p, goal[rows], f0[rows], clear[rows])
    # a goal inside an obstacle is always obstructed
    blocked = ((push > p.k_t * tol_m) & ~free) | (clear <= 0.0)
    return blocked, free, f0, push, clear


def goal_factor(
    p: ControlParams, goal: FloatArray, push: FloatArray, goal_clearance_m: FloatArray
) -> BoolArray:
    """(K,) the follower goals (K, 3) that may carry the GNRON factor sigma(s) = s^n/(s^n +
    s0^n), s the distance to the goal, given the repulsion at the goal ``push`` (K, 3) and the
    goal's clearance (K,):

    - the goal is the only equilibrium on the ray it is pushed along (where the follower is
      held off it without the factor): at every sample s of that ray the attraction
      k_t min(s, d*) beats the weakened push sigma(s) F_r . d, with a margin, up to where the
      ray first meets a ball (the vehicle touching it: it is not pushed through) and out to
      s0 4^(1/n), where sigma = 0.8 (farther the weakened field is within a fifth of the full
      one, and its equilibria are there without the factor); it reached 2 P_o, where balls
      20 m out on the ray left slots 6.5 and 2.0 m from their own ball's surface obstructed;
    - the barrier is kept: every ball's surface at least s0 4^(-1/n) from the goal (sigma >=
      1/5 wherever the vehicle meets a ball), or, for a goal nearer a ball than that, the
      weakened repulsion halfway from the goal to the surface, sigma(c/2) F_r, still at least
      a_max (the barrier, which grows as 1/rho^3 toward the surface while sigma shrinks only
      as s^n, then stops the vehicle before the ball as the full one would).

    The first test replaced the bound ||F_r(goal)|| < 2 k_t s0 (n = 2), which assumed the
    push as large all along the ray as at the goal: it left slots 2-3 m from a ball's surface
    obstructed that the follower reaches (the push falls off as 1/rho^2 away from the ball).
    """
    k = goal.shape[0]
    n = p.gnron_n
    if n <= 0.0 or k == 0:
        return np.zeros(k, dtype=bool)
    s0 = p.gnron_s0_m
    norm = np.sqrt(np.einsum("kx,kx->k", push, push))
    d = push / np.maximum(norm, 1e-12)[:, None]
    # out to where the factor still weakens the push by a fifth or more (sigma <= 0.8): farther,
    # the field is within a fifth of the full one, whose equilibria are there without it
    s = _RAY_S * min(2.0 * p.p_o_m, s0 * 4.0 ** (1.0 / n))
    pts = (goal[:, None, :] + s[None, :, None] * d[:, None, :]).reshape(-1, 3)
    f, _, clr = mission_repulsion(p, pts, with_potential=False)
    along = np.einsum("ksx,kx->ks", f.reshape(k, s.size, 3), d)
    sig = s**n / (s**n + s0**n)
    pull = p.k_t * np.minimum(s, p.d_star_m)
    # the ray ends where the vehicle would touch a ball: it cannot be pushed through one, and
    # beyond (inside it or on its far side) no point is a place it could be held at
    on_ray = np.cumprod(clr.reshape(k, s.size) > 0.0, axis=1).astype(bool)
    unique = np.all((sig[None, :] * along < _RAY_MARGIN * pull[None, :]) | ~on_ray, axis=1)
    far = goal_clearance_m >= s0 * 4.0 ** (-1.0 / n)
    near = ~far & (goal_clearance_m > 0.0)
    barrier = far.copy()
    if near.any():
        half = 0.5 * goal_clearance_m[near]
        x = goal[near] - half[:, None] * d[near]
        fh, _, _ = mission_repulsion(p, x, with_potential=False)
        sig_h = half**n / (half**n + s0**n)
        barrier[near] = sig_h * np.linalg.norm(fh, axis=1) >= p.a_max_m_s2
    ok = (unique | (norm <= 1e-12)) & barrier
    return np.asarray(ok, dtype=bool)


def goal_blocked(p: ControlParams, goal: FloatArray, rows: IntArray) -> tuple[BoolArray, BoolArray]:
    """For the vehicles ``rows``: (their goal (``goal`` (N, 3)) is obstructed (K,), it may
    carry the GNRON factor (K,), ``goal_factor``): the ``reachable_points`` test without the
    reachable point, one repulsion sum per goal."""
    if p.m == 0 or rows.size == 0:
        return np.zeros(rows.size, dtype=bool), np.ones(rows.size, dtype=bool)
    tol = np.where(p.leader_mask[rows], p.goal_radius_m, p.slot_tolerance_m)
    blocked, free, _, _, _ = _blocked(p, goal[rows], tol, p.leader_mask[rows])
    return blocked, free


def reachable_points(
    p: ControlParams,
    goal: FloatArray,
    tol_m: FloatArray,
    lead_rows: BoolArray,
    toward: FloatArray,
) -> tuple[BoolArray, FloatArray, FloatArray]:
    """For K goals (K, 3) with tolerances (K,): (blocked (K,), p* (K, 3), goal clearance (K,)).

    ``lead_rows`` (K,) marks the leader's target (its repulsion carries the GNRON factor);
    ``toward`` (K, 3): the vehicles' positions, whose side is taken where the repulsion at the
    goal has no direction (a goal at a ball's centre: every way out is then as near);
    elsewhere, inside a ball too, p* lies along the repulsion at the goal (the nearest exit).
    """
    k = goal.shape[0]
    reach = np.full((k, 3), np.nan)
    if p.m == 0 or k == 0:
        return np.zeros(k, dtype=bool), reach, np.full(k, np.inf)
    blocked, _, f0, push, clear = _blocked(p, goal, tol_m, lead_rows)
    inside = clear <= 0.0
    if not blocked.any():
        return blocked, reach, clear
    rows = np.flatnonzero(blocked)
    g = goal[rows]
    side = toward[rows] - g
    # the nearest way out is along the repulsion at the goal (radial, inside a ball); only
    # where it has no direction (a goal at a ball's centre, or balanced) is every way out as
    # near, and the vehicle's side is the one it took
    free = push[rows] <= 1e-9
    # within the tolerance of a ball's centre every exit is within twice the tolerance as near
    # (and the repulsion's direction there is rounding noise)
    deep = np.flatnonzero(inside[rows])
    if deep.size:
        d = np.linalg.norm(g[deep, None, :] - p.centers_m[None, :, :], axis=2)
        k = np.argmin(d - p.radii_m[None, :], axis=1)
        free[deep] |= d[np.arange(deep.size), k] <= tol_m[rows][deep]
    dirn = np.where(free[:, None], side, f0[rows])
    d = dirn / np.maximum(np.linalg.norm(dirn, axis=1), 1e-12)[:, None]
    lead = lead_rows[rows]
    x = _balance(p, g, d, lead)
    # with several balls (or a curved surface) the repulsion turns as the vehicle is pushed
    # out: the equilibrium x satisfies k_t (x - g) || F_r(x), so turn the ray to the repulsion
    # where the last balance lies and balance again, until it stops turning
    turn = np.flatnonzero(~free)
    for _ in range(_TURNS if turn.size else 0):
        f_r, _ = _rep(p, x[turn], g[turn], lead[turn])
        n = np.linalg.norm(f_r, axis=1)
        ok = n > 1e-9
        if not ok.any():
            break
        turn = turn[ok]
        new = f_r[ok] / n[ok, None]
        moved = np.linalg.norm(new - d[turn], axis=1) > 1e-6
        if not moved.any():
            break
        turn, new = turn[moved], new[moved]
        d[turn] = new
        x[turn] = _balance(p, g[turn], new, lead[turn])
    reach[rows] = x
    return blocked, reach, clear


def _balance(p: ControlParams, g: FloatArray, d: FloatArray, lead: BoolArray) -> FloatArray:
    """(K, 3) where attraction to g and the repulsion balance along the unit rays d from g
    (bisection on the net force along d, out to 2 P_o)."""
    lo = np.zeros(g.shape[0])
    hi = np.full(g.shape[0], 2.0 * p.p_o_m)
    for _ in range(_BISECT):
        mid = 0.5 * (lo + hi)
        x = g + mid[:, None] * d
        f_r, _ = _rep(p, x, g, lead)
        net = np.einsum("kx,kx->k", attraction(x, g, p.k_t, p.d_star_m) + f_r, d)
        out = net > 0.0  # still pushed outward: the balance lies farther out
        lo = np.where(out, mid, lo)
        hi = np.where(out, hi, mid)
    out_x: FloatArray = g + (0.5 * (lo + hi))[:, None] * d
    return out_x


def _held_off(
    p: ControlParams, q: FloatArray, goal: FloatArray, tol_m: FloatArray, lead_rows: BoolArray
) -> tuple[BoolArray, FloatArray, FloatArray, BoolArray]:
    """For K vehicles at q (K, 3) pulled to goal (K, 3): ``reachable_points`` (blocked, p*,
    goal clearance) and whether each is no farther from its goal than p* is (within its
    tolerance): as near as the obstacle lets it be (where it sits beside p* a neighbour or a
    second ball holds it; on the far side of a ball it is farther than that)."""
    blocked, reach, clear = reachable_points(p, goal, tol_m, lead_rows, q)
    on = np.zeros(q.shape[0], dtype=bool)
    if blocked.any():
        g = goal[blocked]
        allowed = np.linalg.norm(reach[blocked] - g, axis=1)
        on[blocked] = np.linalg.norm(q[blocked] - g, axis=1) <= allowed + tol_m[blocked]
    return blocked, reach, clear, on


def held_off(p: ControlParams, q: FloatArray, goal: FloatArray, rows: IntArray) -> BoolArray:
    """(K,) for the vehicles ``rows``: their goal (``goal`` (N, 3)) is obstructed and they are
    as near it as the obstacle allows (``arrival``'s test, speed not looked at). The escape
    does not fire for them: circling the obstacle cannot bring them nearer."""
    tol = np.where(p.leader_mask[rows], p.goal_radius_m, p.slot_tolerance_m)
    return _held_off(p, q[rows], goal[rows], tol, p.leader_mask[rows])[3]


def arrival(
    p: ControlParams,
    q: FloatArray,
    v: FloatArray,
    present: BoolArray | None = None,
    rows: IntArray | None = None,
) -> Arrival:
    """The arrival verdict at one state (q, v (N, 3); ``present`` (N,), default all).

    ``rows``: only these vehicles' goals get the obstacle geometry (a companion judges itself:
    for every vehicle it cost each companion O(N) repulsion sums per tick); the others count
    as in place only when strictly within their tolerance, so ``arrived`` is then not the
    swarm's verdict, only the rows' fields are."""
    pres = p.all_present if present is None else np.asarray(present, dtype=bool)
    n, lead = p.n, p.leader
    nan = np.full(n, np.nan)
    if not pres[lead]:
        no = np.zeros(n, dtype=bool)
        return Arrival(
            False, False, no, no, no, nan, np.zeros(n), np.full((n, 3), np.nan), nan, nan
        )
    qz = np.where(pres[:, None], q, 0.0)
    vz = np.where(pres[:, None], v, 0.0)
    goal = qz[lead][None, :] + p.offsets_m
    goal[lead] = p.target_m
    tol = np.full(n, p.slot_tolerance_m)
    tol[lead] = p.goal_radius_m
    resid = np.where(pres, np.linalg.norm(qz - goal, axis=1), np.nan)
    slow = np.einsum("ik,ik->i", vz, vz) <= p.goal_speed_m_s**2
    strict = pres & slow & (resid <= tol)
    blocked = np.zeros(n, dtype=bool)
    obstructed = np.zeros(n, dtype=bool)
    allowed = np.zeros(n)
    reach = np.full((n, 3), np.nan)
    clear = np.full(n, np.inf)
    # the geometry of every goal the vehicle is not within (moving or not: SettleWindow
    # averages the excess over time, so a vehicle that is not slow at this sample counts too)
    far = pres & (resid > tol)
    if rows is not None:
        mine = np.zeros(n, dtype=bool)
        mine[rows] = True
        far &= mine
    rest = np.flatnonzero(far)
    if rest.size and p.m:
        b, r, c, on = _held_off(p, qz[rest], goal[rest], tol[rest], p.leader_mask[rest])
        blocked[rest], reach[rest], clear[rest] = b, r, c
        hit = rest[b]
        allowed[hit] = np.linalg.norm(reach[hit] - goal[hit], axis=1)
        obstructed[rest[on & slow[rest]]] = True
    in_place = strict | obstructed
    everyone = bool(np.all(in_place[pres]))
    return Arrival(
        arrived=everyone,
        strict=bool(np.all(strict[pres])),
        in_place=in_place,
        obstructed=obstructed,
        blocked=blocked,
        residual_m=resid,
        allowed_m=allowed,
        reachable_m=reach,
        goal_clearance_m=clear,
        excess_m=resid - tol - allowed,
    )


class SettleWindow:
    """Each vehicle's arrival over the last ``settle_s`` (module docstring): ``add`` one verdict
    per sample (samples evenly spaced in time: control ticks, simulator steps, log samples),
    get who is in place over the window. ``rows`` limits it to some vehicles (a companion
    judges only itself). A vehicle absent at any sample of the window is not in place."""

    def __init__(self, p: ControlParams, settle_s: float, rows: IntArray | None = None) -> None:
        self.rows = np.arange(p.n) if rows is None else np.asarray(rows)
        self.settle_s = float(settle_s)
        self.goal_speed_m_s = p.goal_speed_m_s
        self._samples: deque[tuple[float, FloatArray, FloatArray, FloatArray, BoolArray]]
        self._samples = deque()
        k = self.rows.size
        self._sums = np.zeros((3, k))  # excess, excess over the bare tolerance, speed
        self._present = np.zeros(k, dtype=np.int64)
        self.obstructed = np.zeros(k, dtype=bool)  # in place only thanks to an allowance

    def reset(self) -> None:
        self._samples.clear()
        self._sums[:] = 0.0
        self._present[:] = 0
        self.obstructed[:] = False

    def add(self, t: float, a: Arrival, v: FloatArray) -> BoolArray:
        """Take the verdict ``a`` at time ``t`` with the velocities ``v`` (N, 3); (K,) in place
        over the window, False until the window spans ``settle_s``."""
        rows = self.rows
        pres = np.isfinite(a.residual_m[rows])
        bare = np.where(pres, a.excess_m[rows] + a.allowed_m[rows], 0.0)
        x = np.where(pres, a.excess_m[rows], 0.0)
        speed = np.where(pres, np.linalg.norm(np.nan_to_num(v[rows]), axis=1), 0.0)
        self._samples.append((t, x, bare, speed, pres))
        self._sums += (x, bare, speed)
        self._present += pres
        eps = 1e-9
        # keep the newest sample at or before t - settle_s as the oldest: the window spans it
        while len(self._samples) > 1 and self._samples[1][0] <= t - self.settle_s + eps:
            _, ox, ob, osp, op = self._samples.popleft()
            self._sums -= (ox, ob, osp)
            self._present -= op
        n = len(self._samples)
        full = self._samples[0][0] <= t - self.settle_s + eps
        mean = self._sums / n
        in_place: BoolArray = (
            full & (self._present == n) & (mean[0] <= eps) & (mean[2] <= self.goal_speed_m_s)
        )
        self.obstructed = in_place & (mean[1] > eps)
        return in_place
