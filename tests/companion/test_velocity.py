"""fly/velocity.py: the velocity estimate made consistent with the position estimate."""

from __future__ import annotations

import numpy as np

from companion.fly.velocity import VelocityConsistency

DT = 0.02  # 50 Hz, LOCAL_POSITION_NED's rate


def feed(vc: VelocityConsistency, t: np.ndarray, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.array([vc.correct(float(t[k]), q[k], v[k]) for k in range(t.size)])


def test_consistent_estimates_are_left_alone_while_the_vehicle_accelerates() -> None:
    t = np.arange(0.0, 10.0, DT)
    w = 1.5  # rad/s: 3 m/s peak, 4.5 m/s^2 peak
    q = np.stack([2.0 * np.sin(w * t), np.cos(w * t), 0.1 * t], axis=1)
    v = np.stack([2.0 * w * np.cos(w * t), -w * np.sin(w * t), np.full_like(t, 0.1)], axis=1)
    out = feed(VelocityConsistency(), t, q, v)
    assert np.max(np.abs(out - v)) < 0.01


def test_a_velocity_the_position_does_not_show_is_removed() -> None:
    # PX4 SIH after braking: 0.4 m/s reported, the position creeping at 0.09 m/s, with noise
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 6.0, DT)
    q = np.stack([0.09 * t, np.zeros_like(t), np.zeros_like(t)], axis=1)
    q += rng.normal(0.0, 0.01, q.shape)
    v = np.tile([0.4, 0.0, 0.0], (t.size, 1)) + rng.normal(0.0, 0.02, q.shape)
    out = feed(VelocityConsistency(), t, q, v)
    late = out[t > 1.5]
    assert np.all(np.abs(late[:, 0] - 0.09) < 0.1)  # the bias was 0.31
    assert np.all(np.abs(late[:, 1:]) < 0.1)


def test_a_position_reset_is_not_read_as_a_velocity() -> None:
    t = np.arange(0.0, 4.0, DT)
    q = np.zeros((t.size, 3))
    q[t >= 2.0, 0] += 3.0  # the estimator jumps 3 m
    v = np.zeros((t.size, 3))
    vc = VelocityConsistency()
    out = feed(vc, t, q, v)
    assert vc.restarts == 1
    assert np.max(np.abs(out)) < 1e-9


def test_a_gap_in_the_samples_restarts_the_window() -> None:
    vc = VelocityConsistency()
    t = np.arange(0.0, 2.0, DT)
    feed(vc, t, np.zeros((t.size, 3)), np.zeros((t.size, 3)))
    t2 = np.arange(5.0, 5.2, DT)  # 3 s without samples, then moving: too short to judge
    out = feed(vc, t2, np.zeros((t2.size, 3)), np.tile([1.0, 0.0, 0.0], (t2.size, 1)))
    assert vc.restarts == 1
    assert np.allclose(out[:, 0], 1.0)


def test_the_bias_is_bounded() -> None:
    t = np.arange(0.0, 3.0, DT)
    v = np.tile([5.0, 0.0, 0.0], (t.size, 1))  # 5 m/s the position never shows
    q = np.zeros((t.size, 3))
    vc = VelocityConsistency()
    out = feed(vc, t, q, v)
    assert vc.restarts > 0 or np.linalg.norm(vc.bias_m_s) <= 1.0 + 1e-9
    assert np.all(np.linalg.norm(out, axis=1) >= 4.0 - 1e-9)
