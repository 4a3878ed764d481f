"""The autopilot's velocity estimate made consistent with its own position estimate (pure).

Why: PX4's EKF2 (measured on PX4 SIH) reports, for seconds after a vehicle has braked, a
velocity 0.3-0.6 m/s off what its position estimate does: LOCAL_POSITION_NED says 0.4 m/s
while x moves 0.09 m/s. Not every vehicle is off by the same amount, and the law's damping is
relative (DESIGN: -k_d (v_i - v_L)), so a follower whose velocity reads 0.5 m/s differently
from its leader's is held off its slot by k_d/k_f * 0.5 m, for good: 0.45-0.52 m on one of
three PX4 SITL followers while the other sat within 0.06 m. The formation lives in the
position estimate, so its damping must agree with it.

How: over a sliding window, the position change says what the mean velocity was exactly,
whatever the acceleration: ``q(t) - q(t - W) = integral of v``. The bias is the difference
between the integral of the reported velocity (trapezoids over the samples) and the position
change, divided by W; the corrected velocity is ``v - bias``. Nothing is differentiated, so
the position's noise enters divided by W, not by the sample period. A step in position that
the velocity does not explain (an estimator reset, a GPS glitch) restarts the window instead
of being read as a velocity. With consistent estimates (ArduCopter's EKF3, the emulator's
ideal vehicles) the bias stays near zero.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.core.types import FloatArray


@dataclass(frozen=True, slots=True)
class VelocitySettings:
    """window_s: the window the bias is measured over; max_gap_s: a longer gap between samples
    restarts it; reset_m: a position step this much larger than the velocity explains is a
    reset and restarts it; max_bias_m_s: the largest bias believed (larger is clipped)."""

    window_s: float = 1.0
    max_gap_s: float = 0.5
    reset_m: float = 0.5
    max_bias_m_s: float = 1.0


class VelocityConsistency:
    """Feed it every (t, q, v) sample in order; ``correct`` returns ``v - bias``."""

    def __init__(self, settings: VelocitySettings | None = None) -> None:
        self.settings = settings or VelocitySettings()
        # (t, q, integral of v from the window's first sample)
        self._window: deque[tuple[float, FloatArray, FloatArray]] = deque()
        self._last_v = np.zeros(3)
        self.bias_m_s = np.zeros(3)
        self.restarts = 0

    def correct(self, t_s: float, q_m: FloatArray, v_m_s: FloatArray) -> FloatArray:
        s = self.settings
        q = np.asarray(q_m, dtype=float)
        v = np.asarray(v_m_s, dtype=float)
        w = self._window
        if w:
            t1, q1, i1 = w[-1]
            dt = t_s - t1
            if dt <= 0.0:
                return np.asarray(v - self.bias_m_s)  # a repeated sample: nothing new
            step = 0.5 * (v + self._last_v) * dt
            if dt > s.max_gap_s or float(np.linalg.norm(q - q1 - step)) > s.reset_m:
                w.clear()
                self.restarts += 1
            else:
                w.append((t_s, q, i1 + step))
        if not w:
            w.append((t_s, q, np.zeros(3)))
        self._last_v = v
        while len(w) > 2 and w[-1][0] - w[1][0] >= s.window_s:
            w.popleft()
        t0, q0, i0 = w[0]
        span = w[-1][0] - t0
        if span >= 0.5 * s.window_s:
            bias = ((w[-1][2] - i0) - (q - q0)) / span
            norm = float(np.linalg.norm(bias))
            if norm > s.max_bias_m_s:
                bias *= s.max_bias_m_s / norm
            self.bias_m_s = bias
        return np.asarray(v - self.bias_m_s)
