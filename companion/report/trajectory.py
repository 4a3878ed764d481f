"""The sampled trajectory of a whole swarm: what `iapf simulate` and `iapf run` both report on.

This is the contract between the producers (the ideal-model simulator, the companion logs
merged by `iapf run`) and the consumers (summary metrics, the data file, the plots).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class Trajectory:
    """T samples of N vehicles, all in the mission ENU frame (x east, y north, z up) [SI].

    vehicle_ids:      (N,) mission vehicle ids, in mission order
    leader:           index of the leader in vehicle_ids
    t_s:              (T,) sample times [s], increasing, from the start of the "go" phase
    q_m:              (T, N, 3) positions [m]
    v_m_s:            (T, N, 3) velocities [m/s]
    u_m_s2:           (T, N, 3) commanded (saturated) acceleration [m/s^2]
    f_attract:        (T, N, 3) attraction to target (leader) or slot (followers) [m/s^2]
    f_repulse:        (T, N, 3) sum of obstacle repulsions [m/s^2]
    f_formation:      (T, N, 3) sum of pairwise formation forces [m/s^2]
    f_escape:         (T, N, 3) rotating-field force [m/s^2] (zero when inactive)
    escape_active:    (T, N) rotating field on
    goal_m:           (T, N, 3) where each vehicle is pulled to: the target for the leader,
                      its formation slot for a follower
    tracking_error_m: (T, N) ||q_i - s_i|| for followers; NaN for the leader
    energy:           (T,) the Lyapunov function of eq. 18 (NaN where not computed)

    Optional, for producers that integrate finer than they sample (the simulator steps at
    ~100 Hz and samples at 10-20 Hz, so a close pass between two samples could be missed):
    exact_min_separation_m: smallest distance between any two vehicles over the run [m]
    exact_min_clearance_m:  smallest obstacle clearance (distance to a ball surface minus the
                            vehicle radius) of any vehicle over the run [m]
    The report uses min(exact, value found on the samples), and None means "not tracked".
    """

    vehicle_ids: tuple[str, ...]
    leader: int
    t_s: FloatArray
    q_m: FloatArray
    v_m_s: FloatArray
    u_m_s2: FloatArray
    f_attract: FloatArray
    f_repulse: FloatArray
    f_formation: FloatArray
    f_escape: FloatArray
    escape_active: BoolArray
    goal_m: FloatArray
    tracking_error_m: FloatArray
    energy: FloatArray
    exact_min_separation_m: float | None = None
    exact_min_clearance_m: float | None = None

    @property
    def n_samples(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def n_vehicles(self) -> int:
        return len(self.vehicle_ids)
