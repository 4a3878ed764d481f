"""The per-vehicle controller (pure): reference model, limits, geofence, re-sync, hold."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from companion.core.params import control_params, with_extra_balls
from companion.fly.control import Controller, World, ground_floor
from companion.mission import load_mission

DEMO = Path(__file__).resolve().parents[2] / "missions" / "demo.yaml"


def world(t: float, q: np.ndarray, v: np.ndarray, present: np.ndarray) -> World:
    return World(t, q.copy(), v.copy(), present.copy())


def setup(
    index: int, fence: tuple[np.ndarray, np.ndarray] | None = None, *, guide: bool = True
) -> tuple:
    m = load_mission(DEMO)
    p = control_params(m)
    if not guide:
        p = dataclasses.replace(p, escape=dataclasses.replace(p.escape, guide=False))
    q = np.array([v.start_m for v in m.vehicles], dtype=float)
    c = Controller(p, index, start_m=q[p.leader], geofence=fence)
    return m, p, q, c


def test_leader_reference_follows_the_ideal_model_within_limits() -> None:
    m, p, q, c = setup(0)
    v = np.zeros_like(q)
    present = np.array([True, False, False])  # alone: no formation forces holding it back
    dt = 0.04
    speeds, accs = [], []
    for k in range(400):  # 16 s; the vehicle tracks the setpoint perfectly
        sp = c.step(world(k * dt, q, v, present), "go")
        speeds.append(np.linalg.norm(sp.vel_m_s))
        accs.append(np.linalg.norm(sp.acc_m_s2))
        v[0] = sp.vel_m_s
        q[0] = q[0] + sp.vel_m_s * dt
    assert max(speeds) <= p.v_max_m_s + 1e-9
    assert max(accs) <= p.a_max_m_s2 + 1e-9
    assert q[0, 0] > 30.0, "the leader heads for the target (east)"
    assert c.resyncs == 0


def test_reference_resyncs_when_the_vehicle_diverges() -> None:
    m, p, q, c = setup(0)
    v = np.zeros_like(q)
    present = np.ones(p.n, dtype=bool)
    c.step(world(0.0, q, v, present), "go")
    c.step(world(0.04, q, v, present), "go")
    q2 = q.copy()
    q2[0] += np.array([0.0, 5.0, 0.0])  # e.g. a gust or a pilot moved it 5 m
    sp = c.step(world(0.08, q2, v, present), "go")
    assert sp.resynced and c.resyncs == 1
    assert np.linalg.norm(sp.vel_m_s) < 0.5, "re-seeded on the vehicle, not pulling it back"


def test_geofence_brakes_before_the_wall() -> None:
    lo, hi = np.array([-50.0, -50.0, 2.0]), np.array([20.0, 50.0, 60.0])
    m, p, q, c = setup(0, (lo, hi))
    v = np.zeros_like(q)
    present = np.array([True, False, False])
    dt = 0.04
    for k in range(500):
        sp = c.step(world(k * dt, q, v, present), "go")
        v[0] = sp.vel_m_s
        q[0] = q[0] + sp.vel_m_s * dt
    assert q[0, 0] <= hi[0] + 0.05, "never through the east wall (target is beyond it)"
    assert q[0, 0] > hi[0] - 1.0


def test_without_a_geofence_the_law_stops_above_the_ground() -> None:
    """A follower pushed down (a lost neighbour's ball grew over it, SITL-like PX4 in the
    emulator: it flew from 12 m into the ground) brakes before the 2 m floor instead."""
    m = load_mission(DEMO)
    p = control_params(m)
    floor = ground_floor(p, [float(v.start_m[2]) for v in m.vehicles])
    assert floor is not None and floor[0][2] == 2.0 and np.isinf(floor[1]).all()
    ball = np.array([[-6.93, -4.0, 20.0]])  # over F1, down to 4 m: it is pushed below 0
    p2 = with_extra_balls(p, ball, np.array([16.0]))
    q = np.array([v.start_m for v in m.vehicles], dtype=float)
    c = Controller(p2, 1, start_m=q[p.leader], geofence=floor)
    v = np.zeros_like(q)
    present = np.ones(p.n, dtype=bool)
    dt = 0.04
    lowest = np.inf
    for k in range(1500):
        sp = c.step(world(k * dt, q, v, present), "go")
        v[1] = sp.vel_m_s
        q[1] = q[1] + sp.vel_m_s * dt
        lowest = min(lowest, float(q[1, 2]))
    assert lowest >= 1.9, "never below the floor"
    # a mission that flies lower gets a lower floor, one on the ground none
    assert ground_floor(p, [1.0])[0][2] == 0.5  # type: ignore[index]
    assert ground_floor(p, [0.0]) is None


def test_hold_point_converges_and_a_follower_without_leader_brakes() -> None:
    m, p, q, c = setup(0)
    v = np.zeros_like(q)
    present = np.ones(p.n, dtype=bool)
    c.hold_point = q[0] + np.array([0.0, 0.0, 1.0])
    dt = 0.04
    for k in range(500):
        sp = c.step(world(k * dt, q, v, present), "hold_point")
        v[0] = sp.vel_m_s
        q[0] = q[0] + sp.vel_m_s * dt
    assert np.linalg.norm(q[0] - c.hold_point) < 0.01
    # follower F1 moving at 3 m/s east, the leader vanishes: it stops near where it was
    m, p, q, c = setup(1)
    v = np.zeros_like(q)
    v[1] = (3.0, 0.0, 0.0)
    present = np.array([False, True, False])
    start = q[1].copy()
    for k in range(300):
        sp = c.step(world(k * dt, q, v, present), "go")
        assert np.isnan(sp.tracking_error_m)
        v[1] = sp.vel_m_s
        q[1] = q[1] + sp.vel_m_s * dt
    assert np.linalg.norm(v[1]) < 0.05
    assert np.linalg.norm(q[1] - start) < 3.0


def test_follower_uses_the_leader_axis_heard_on_the_bus() -> None:
    m, p, q, c = setup(1)
    v = np.zeros_like(q)
    present = np.ones(p.n, dtype=bool)
    axis = np.array([0.0, 0.0, 1.0])
    sp = c.step(world(0.0, q, v, present), "go", leader_axis=(axis, True))
    assert sp.tracking_error_m < 1e-6, "starts in its slot"
    assert np.array_equal(c.escape.axis[0], axis), "the leader row carries the bus axis"


def fly_delayed(c: Controller, q: np.ndarray, ahead_s: float, delay_s: float) -> list[float]:
    """The leader alone, its vehicle a first-order velocity lag (0.3 s) behind a link whose
    measurements arrive ``delay_s`` / 2 late and whose setpoints act ``delay_s`` / 2 later;
    the controller is told ``ahead_s``. Returns the vehicle's distance past x = 40 m per tick."""
    dt = 0.04
    n_late = round(delay_s / 2 / dt)
    present = np.array([True, False, False])
    pos, vel = q[0].copy(), np.zeros(3)
    seen: list[tuple[float, np.ndarray, np.ndarray]] = []
    pending: list[np.ndarray] = [np.zeros(3)] * n_late
    past = []
    for k in range(600):
        seen.append((k * dt, pos.copy(), vel.copy()))
        if len(seen) > n_late:
            t, qm, vm = seen[-1 - n_late]
            qs, vs = q.copy(), np.zeros_like(q)
            qs[0], vs[0] = qm, vm
            pending.append(c.step(World(t, qs, vs, present), "go", ahead_s=ahead_s).vel_m_s)
        v_sp = pending.pop(0) if len(pending) > n_late else np.zeros(3)
        vel = vel + (v_sp - vel) * dt / 0.3
        pos = pos + vel * dt
        past.append(float(pos[0]))
    return past


def test_a_late_link_is_flown_ahead_of_the_measurement_without_resyncs() -> None:
    """0.6 s round trip: told the delay, the reference runs ahead and is compared with the
    measurement as it was, so it is never re-seeded; not told, the vehicle seems to lag. (The
    paper's law, unguided: its stop in front of the ball and the escape's acceleration are
    where a lag shows; the guide's smooth way round stays within the re-sync bounds.)"""
    m, p, q, told = setup(0, guide=False)
    fly_delayed(told, q, ahead_s=0.6, delay_s=0.6)
    _, _, q2, blind = setup(0, guide=False)
    fly_delayed(blind, q2, ahead_s=0.0, delay_s=0.6)
    assert told.resyncs == 0
    assert blind.resyncs > told.resyncs


def test_stop_brings_a_closing_formation_to_rest_apart() -> None:
    """A swarm hold in go (mode stop): the leader's target moves to where it can stop, the
    followers keep the formation law, so a follower catching up fast stops short of the
    leader instead of braking on its own into it (each vehicle here tracks its setpoint)."""
    m, p, q, _ = setup(0)
    cs = [Controller(p, i, start_m=q[i], geofence=None) for i in range(p.n)]
    slots = q[p.leader] + p.offsets_m
    q = slots.copy()
    q[1] += np.array([-3.0, 0.0, 0.0])  # F1 3 m behind its slot, catching up
    v = np.array([[2.4, 0.0, 0.0], [4.7, 0.6, 0.0], [2.4, 0.0, 0.0]])
    present = np.ones(p.n, dtype=bool)
    stop = q[0] + v[0] * np.linalg.norm(v[0]) / p.a_max_m_s2
    dt, gaps = 0.04, []
    for k in range(250):  # 10 s
        sps = [c.step(world(k * dt, q, v, present), "stop") for c in cs]
        v = np.array([sp.vel_m_s for sp in sps])
        q = q + v * dt
        gaps.append(min(np.linalg.norm(q[i] - q[j]) for i in range(3) for j in range(i)))
    assert min(gaps) >= m.limits.min_separation_m, min(gaps)
    assert np.linalg.norm(v, axis=1).max() < m.tolerances.goal_speed_m_s, "all at rest"
    assert cs[0].stop_point is not None and np.allclose(cs[0].stop_point, stop)
    assert np.linalg.norm(q[0] - stop) < 2.0, "the leader stops where it could"


def test_the_leaders_guide_is_planned_off_the_control_loop(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A plan that takes long (hundreds of balls) does not hold up the tick: the leader is
    pulled at the target until the guide arrives, then along it; followers never plan."""
    import threading

    from companion.fly import control as fly_control

    release = threading.Event()
    calls = []
    real_plan = fly_control.plan

    def slow_plan(params, q):  # type: ignore[no-untyped-def]
        calls.append(q.copy())
        release.wait(30.0)
        return real_plan(params, q)

    monkeypatch.setattr(fly_control, "plan", slow_plan)
    m, p, q, leader = setup(0)
    assert p.escape.guide and leader.planner is not None
    present = np.ones(p.n, dtype=bool)
    v = np.zeros_like(q)
    leader.step(world(0.0, q, v, present), "go")
    assert len(calls) == 1 and leader.escape.guide_m.shape[0] == 0  # still planning
    leader.step(world(0.04, q, v, present), "go")
    assert len(calls) == 1  # one plan at a time
    release.set()
    assert leader.planner._done.wait(30.0)  # the plan finishes (whatever the machine's load)
    leader.step(world(0.08, q, v, present), "go")
    assert leader.escape.guide_m.shape[0] >= 2 and leader.planner.late == 1
    follower = Controller(p, 1, start_m=q[p.leader], geofence=None)
    assert follower.planner is None
    follower.step(world(0.0, q, v, present), "go")
    assert len(calls) == 1
