"""Wind and estimate drift for the ideal-model simulator (``sim.faults``: wind_m_s,
wind_from_deg, gust_m_s, pos_drift_m; seeded by ``sim.seed``).

The same processes as the emulator's (sim_bridge/faults.py), on the ideal vehicle q'' = u:

- wind: a mean from ``wind_from_deg`` plus Gauss-Markov gusts (1 sigma ``gust_m_s``, 4 s,
  vertical a third), pushing with the emulator's airframe drag, 0.3/s times the air speed.
  An autopilot's velocity loop integrates the push away (PX4 MPC_XY_VEL_I_ACC, ArduCopter
  PSC_VELXY_I); on the ideal vehicle an estimate of the push that follows it over
  ``REJECT_TAU_S`` stands in for that integrator, so a steady wind leaves no offset and a gust
  moves the vehicle until it is rejected;
- drift: the estimate the law sees (positions and velocities) is off by a smooth error, a
  Gauss-Markov velocity error (5 s) that the position error integrates and forgets over 30 s,
  1 sigma ``pos_drift_m`` in position. The arrival is judged and the trajectory logged on the
  estimates, as the companions do on the stack; collisions are the true positions'.

The Gauss-Markov step is the emulator's own (sim_bridge/faults.py), written again here: the
companion package and the emulator do not import each other.
"""

from __future__ import annotations

import math

import numpy as np

from companion.core.types import FloatArray
from companion.mission import Mission

WIND_PUSH_PER_S = 0.3  # the emulator's airframe drag, sim_bridge/physics.py [1/s]
GUST_TAU_S = 4.0
REJECT_TAU_S = 2.5  # ~ 1 / MPC_XY_VEL_I_ACC (0.4)
DRIFT_TAU_S = 30.0
DRIFT_VEL_TAU_S = 5.0


def _gauss_markov(
    x: FloatArray, sigma: float, tau_s: float, dt: float, rng: np.random.Generator
) -> FloatArray:
    a = math.exp(-dt / tau_s)
    out: FloatArray = a * x + sigma * math.sqrt(1.0 - a * a) * rng.standard_normal(x.shape)
    return out


class Disturbance:
    """The wind push and the estimate error of N vehicles, advanced sample by sample."""

    def __init__(
        self,
        n: int,
        *,
        wind_m_s: float,
        wind_from_deg: float,
        gust_m_s: float,
        pos_drift_m: float,
        seed: int,
    ) -> None:
        self.rng = np.random.default_rng(seed)
        frm = math.radians(wind_from_deg)  # clockwise from north; the air moves away from it
        self.mean = np.array([-wind_m_s * math.sin(frm), -wind_m_s * math.cos(frm), 0.0])
        self.gust_m_s = gust_m_s
        self.gust = np.zeros((n, 3))
        # the push the autopilot has integrated away [m/s^2]: the mean wind's, hovering before
        self.rejected = np.tile(WIND_PUSH_PER_S * self.mean, (n, 1))
        self.pos_drift_m = pos_drift_m
        tp, tv = DRIFT_TAU_S, DRIFT_VEL_TAU_S
        # stationary var(pos) = sigma_v^2 tv tp^2 / (tv + tp) for e' = w - e / tp
        self._vel_sigma = pos_drift_m * math.sqrt((tv + tp) / (tv * tp * tp))
        self.pos_error = np.zeros((n, 3))
        self.vel_error = np.zeros((n, 3))

    @classmethod
    def of(cls, mission: Mission) -> Disturbance | None:
        """The mission's disturbance, None when it has neither wind nor drift."""
        f = mission.sim.faults
        if f.wind_m_s == 0.0 and f.gust_m_s == 0.0 and f.pos_drift_m == 0.0:
            return None
        return cls(
            len(mission.vehicles),
            wind_m_s=f.wind_m_s,
            wind_from_deg=f.wind_from_deg,
            gust_m_s=f.gust_m_s,
            pos_drift_m=f.pos_drift_m,
            seed=mission.sim.seed,
        )

    @property
    def drifts(self) -> bool:
        return self.pos_drift_m > 0.0

    def wind(self) -> FloatArray:
        """(N, 3) ENU wind at each vehicle [m/s]."""
        out: FloatArray = self.mean[None, :] + self.gust
        return out

    def push(self) -> FloatArray:
        """(N, 3) what the wind adds to the commanded acceleration, net of what the
        autopilot has rejected so far [m/s^2]."""
        out: FloatArray = WIND_PUSH_PER_S * self.wind() - self.rejected
        return out

    def seen(self, q: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The estimate of the true (q, v) that the law is evaluated on."""
        if not self.drifts:
            return q, v
        return q + self.pos_error, v + self.vel_error

    def advance(self, dt: float) -> None:
        """Advance gusts, the rejection and the drift by ``dt`` [s]."""
        if self.gust_m_s > 0.0:
            self.gust = _gauss_markov(self.gust, self.gust_m_s, GUST_TAU_S, dt, self.rng)
            self.gust[:, 2] *= 0.3
        a = 1.0 - math.exp(-dt / REJECT_TAU_S)
        self.rejected = self.rejected + a * (WIND_PUSH_PER_S * self.wind() - self.rejected)
        if self.drifts:
            self.vel_error = _gauss_markov(
                self.vel_error, self._vel_sigma, DRIFT_VEL_TAU_S, dt, self.rng
            )
            self.pos_error = self.pos_error + (self.vel_error - self.pos_error / DRIFT_TAU_S) * dt
