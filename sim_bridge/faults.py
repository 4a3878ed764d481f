"""Fault injection: packet loss, latency, GPS/estimator noise and wind, from one injected RNG (pure).

Every random draw comes from the ``numpy.random.Generator`` given at construction, so a run with
the same ``--seed`` and the same inputs draws the same faults. Times are simulated seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .physics import F64

EARTH_RADIUS_M = 6_371_000.0
#: the horizontal accuracy a GPS receiver reports with a good fix, no faults [m] (GPS_RAW_INT h_acc)
H_ACC_M = 0.5


@dataclass(frozen=True, slots=True)
class FaultConfig:
    loss: float = 0.0  # probability that a datagram (either way) is dropped
    latency_s: float = 0.0  # one-way delay added to every datagram [s]
    jitter_s: float = 0.0  # uniform extra delay in [0, jitter] [s]
    gps_noise_m: float = 0.0  # white noise on GPS_RAW_INT position (1 sigma) [m]
    pos_drift_m: float = 0.0  # slowly wandering estimator error on reported positions (1 sigma) [m]
    wind_m_s: float = 0.0  # mean wind speed [m/s]
    wind_dir_deg: float = 270.0  # direction the wind blows FROM, clockwise from north [deg]
    gust_m_s: float = 0.0  # gust intensity (1 sigma) [m/s]
    # MAV_CMD ids whose COMMAND_ACK is never sent (the command itself is carried out): a
    # companion must judge such a command by the vehicle's state
    drop_ack: tuple[int, ...] = ()
    # message names whose first reply to each vehicle's peer is not sent (e.g. a lost
    # MISSION_REQUEST_INT or MISSION_ACK): the peer's retry must recover it
    drop_first: tuple[str, ...] = ()

    @property
    def any_wind(self) -> bool:
        return self.wind_m_s > 0.0 or self.gust_m_s > 0.0


class Faults:
    """Draws the faults of N vehicles from ``rng``."""

    #: the drift is an estimate's error, so it is smooth: a velocity error (Gauss-Markov,
    #: DRIFT_VEL_TAU_S) that the position error integrates and forgets over DRIFT_TAU_S, as
    #: an EKF's does; its 1-sigma speed is set so that the position's is pos_drift_m
    DRIFT_TAU_S = 30.0
    DRIFT_VEL_TAU_S = 5.0
    GUST_TAU_S = 4.0

    def __init__(self, cfg: FaultConfig, n: int, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.n = n
        self.rng = rng
        self.pos_error = np.zeros((n, 3))
        self.vel_error = np.zeros((n, 3))  # the drift's rate: reported velocities carry it too
        tp, tv = self.DRIFT_TAU_S, self.DRIFT_VEL_TAU_S
        # stationary var(pos) = sigma_v^2 tv tp^2 / (tv + tp) for p' = v - p / tp
        self._drift_vel_sigma = cfg.pos_drift_m * math.sqrt((tv + tp) / (tv * tp * tp))
        frm = math.radians(cfg.wind_dir_deg)
        # Wind blowing FROM direction frm moves air TOWARDS frm + 180 deg.
        self.mean_wind = np.array(
            [-cfg.wind_m_s * math.cos(frm), -cfg.wind_m_s * math.sin(frm), 0.0]
        )
        self.gust = np.zeros((n, 3))
        self.dropped_in = 0
        self.dropped_out = 0
        self.dropped_acks = 0
        self.dropped_firsts = 0
        self._dropped_first: set[tuple[int, str]] = set()

    def drop_in(self) -> bool:
        if self.cfg.loss > 0.0 and self.rng.random() < self.cfg.loss:
            self.dropped_in += 1
            return True
        return False

    def drop_out(self) -> bool:
        if self.cfg.loss > 0.0 and self.rng.random() < self.cfg.loss:
            self.dropped_out += 1
            return True
        return False

    def drops_first(self, i: int, kind: str) -> bool:
        """Whether this reply of vehicle ``i`` is its first ``kind`` (withheld, counted)."""
        if kind not in self.cfg.drop_first or (i, kind) in self._dropped_first:
            return False
        self._dropped_first.add((i, kind))
        self.dropped_firsts += 1
        return True

    def drops_ack(self, command: int) -> bool:
        """Whether the COMMAND_ACK for ``command`` is withheld (counted)."""
        if command in self.cfg.drop_ack:
            self.dropped_acks += 1
            return True
        return False

    def delay_s(self) -> float:
        d = self.cfg.latency_s
        if self.cfg.jitter_s > 0.0:
            d += self.cfg.jitter_s * float(self.rng.random())
        return d

    @property
    def delays(self) -> bool:
        return self.cfg.latency_s > 0.0 or self.cfg.jitter_s > 0.0

    def drop_rate_percent(self) -> float:
        return 100.0 * self.cfg.loss

    def advance(self, dt: float) -> None:
        """Advance the slowly varying processes (estimator drift, gusts) by ``dt``."""
        if self.cfg.pos_drift_m > 0.0:
            self.vel_error = _gauss_markov(
                self.vel_error, self._drift_vel_sigma, self.DRIFT_VEL_TAU_S, dt, self.rng
            )
            self.pos_error = (
                self.pos_error + (self.vel_error - self.pos_error / self.DRIFT_TAU_S) * dt
            )
        if self.cfg.gust_m_s > 0.0:
            self.gust = _gauss_markov(self.gust, self.cfg.gust_m_s, self.GUST_TAU_S, dt, self.rng)
            self.gust[:, 2] *= 0.3

    def wind(self) -> F64:
        """(N, 3) NED wind at each vehicle [m/s]."""
        return np.asarray(self.mean_wind[None, :] + self.gust, dtype=float)

    def h_acc_m(self) -> float:
        """GPS_RAW_INT's h_acc [m]: a receiver's 0.5 m, grown by the noise and the drift given
        (a receiver knows its own accuracy: its estimate covers the wander it reports)."""
        return math.hypot(H_ACC_M, self.cfg.gps_noise_m, self.cfg.pos_drift_m)

    def gps_raw(self, i: int, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        s = self.cfg.gps_noise_m
        if s <= 0.0:
            return lat, lon, alt
        dn, de, dd = self.rng.normal(0.0, s, 3)
        dlat = math.degrees(dn / EARTH_RADIUS_M)
        dlon = math.degrees(de / (EARTH_RADIUS_M * max(math.cos(math.radians(lat)), 1e-6)))
        return lat + dlat, lon + dlon, alt - 1.5 * dd


def _gauss_markov(x: F64, sigma: float, tau_s: float, dt: float, rng: np.random.Generator) -> F64:
    a = math.exp(-dt / tau_s)
    return np.asarray(
        a * x + sigma * math.sqrt(1.0 - a * a) * rng.standard_normal(x.shape), dtype=np.float64
    )
