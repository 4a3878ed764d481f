"""Value types of the control core: parameters, escape state, step output (frozen, slotted).

Arrays are numpy float64 in the mission ENU frame (x east, y north, z up), SI units. Shapes use
N for the number of vehicles (mission order) and M for the number of ball obstacles.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from companion.core.grid import ObstacleGrid

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

#: how long the followers may take to reach their slots before the go [s] (a companion then
#: stops: "formation not assembled in time"; the simulator stops "not assembled")
ASSEMBLE_TIMEOUT_S = 60.0


@dataclass(frozen=True, slots=True)
class EscapeParams:
    """Rotating-field detector and magnitude (see docs/missions.md, section escape)."""

    enabled: bool
    k_e: float  # base magnitude [m/s^2]
    magnitude_ratio: float  # times |resultant repulsion|
    magnitude_cap: float  # [m/s^2]
    eta: float  # stall threshold on |F_a + F_r + F_f| [m/s^2]
    stall_speed: float  # [m/s]
    confirm_s: float  # trigger condition must hold this long [s]
    progress_window_s: float
    progress_min_m: float
    oppose_cos: float  # activate when n_rep . g_hat <= -oppose_cos
    release_cos: float  # release when n_rep . g_hat > -release_cos
    timeout_s: float
    cooldown_s: float
    max_activations: int
    stuck_follower_min_m: float  # follower trigger distance while the leader is stuck [m]
    goal_radius_m: float  # leader within this of the target and ...
    goal_speed_m_s: float  # ... slower than this: followers do not escape (any more)
    relax_beyond_m: float  # a stuck leader relaxes the followers' trigger only this far out [m]
    memory_radius_m: float  # activations that start this close count as the same place [m]
    max_repeats: int  # ... and at most this many start at one place (per vehicle)
    guide: bool = False  # the leader follows the lone-vehicle shortest path (core/guide.py)
    guide_clearance_m: float = 0.0  # off the balls, beyond vehicle radius + half width [m]
    guide_lookahead_m: float = 12.0  # the leader is pulled this far along it [m]
    guide_replan_m: float = 10.0  # planned again when the leader is farther off it [m] ...
    guide_replan_s: float = 2.0  # ... at most this often [s]
    guide_half_width_max_m: float = 12.0  # the half width counted, at most [m]
    # the guide stays in this box (the geofence; else above 2 m) [m]
    guide_box_min_m: tuple[float, float, float] = (-np.inf, -np.inf, 2.0)
    guide_box_max_m: tuple[float, float, float] = (np.inf, np.inf, np.inf)


@dataclass(frozen=True, slots=True)
class ControlParams:
    """Everything the control law needs, compiled once from a Mission (no I/O afterwards).

    leader:        index of the leader
    target_m:      (3,) ENU target of the leader [m]
    psi_rad:       formation heading, CCW from east [rad]
    offsets_m:     (N, 3) slot offsets from the leader rotated into ENU [m] (leader row = 0)
    adjacency:     (N, N) bool, symmetric, False diagonal: graph edges (eq. 2)
    d_des_m:       (N, N) desired pair distances ||o_i - o_j|| [m]
    avoid_range_m: (N, N) range P_v of the short-range repulsion between any two vehicles
                   (graph neighbours or not): min(gains.p_v_m, d_ij - 2 r_vehicle), so a
                   formation on its slots feels none
    centers_m:     (M, 3) obstacle centres [m]; radii_m (M,) obstacle radii [m], in the cell
                   order of ``obstacle_grid`` (not in mission order)
    preferred_m:   (3,) unit ENU direction used to break exact symmetry (formation left)
    """

    n: int
    leader: int
    target_m: FloatArray
    psi_rad: float
    offsets_m: FloatArray
    adjacency: BoolArray
    d_des_m: FloatArray
    d_des_max_m: float  # largest desired pair distance [m]
    k_v: float  # vehicle-vehicle repulsion gain [m^4/s^2]
    avoid_range_m: FloatArray  # (N, N) its range per pair (0 on the diagonal) [m]
    avoid_scan_m: float  # pairs closer than this are looked at (2 r_vehicle + max range) [m]
    keep_push_m: FloatArray  # (N, N) 2 r_vehicle + avoid range: the push inside never fades [m]
    centers_m: FloatArray
    radii_m: FloatArray
    obstacle_grid: ObstacleGrid | None
    preferred_m: FloatArray
    k_a: float
    k_t: float
    k_r: float
    k_d: float
    p_o_m: float
    d_star_m: float
    rho_min_m: float
    vehicle_radius_m: float
    gnron_n: float  # 0 when the GNRON factor is off
    gnron_s0_m: float
    v_max_m_s: float
    a_max_m_s2: float
    climb_m_s: float
    descent_m_s: float
    min_separation_m: float
    goal_radius_m: float
    goal_speed_m_s: float
    slot_tolerance_m: float
    settled_force_m_s2: float  # net force under which a follower at an obstructed slot settled
    escape: EscapeParams
    trigger_min_m: FloatArray  # (N,) no escape trigger closer to the goal than this [m]
    all_present: BoolArray  # (N,) all True
    leader_mask: BoolArray  # (N,) True for the leader only

    @property
    def m(self) -> int:
        return int(self.radii_m.shape[0])

    @property
    def is_leader(self) -> BoolArray:
        """(N,) True for the leader only."""
        return self.leader_mask


@dataclass(frozen=True, slots=True)
class EscapeState:
    """Per-vehicle state of the rotating field (all arrays (N,) unless said otherwise).

    active:             rotating field on
    axis:               (N, 3) latched unit rotation axis k (zeros: none latched yet).
                        A follower's field turns about the LEADER's axis when it has one; a
                        companion injects the axis heard on the bus with ``with_leader_axis``.
    since_s:            activation time [s] (-inf when never active)
    start_dist_m:       distance to the goal at the last activation [m] (inf before)
    cooldown_until_s:   no new activation before this time [s]
    activations:        number of activations so far (int)
    candidate_since_s:  since when the trigger condition holds [s] (NaN when it does not)
    window_start_s:     start of the current no-progress window [s]
    window_ref_m:       distance to goal at the window start [m] (NaN before the first step)
    no_progress:        verdict of the last complete window
    starts_m:           (N, K, 3) where each vehicle was when its activations started [m]
                        (NaN rows unused; K grows with the activations; (0, 0, 3) before any)
    guide_m:            (K, 3) the leader's guide (escape.guide; (0, 3) before it is planned)
    guide_planned_s:    when it was planned [s]
    """

    active: BoolArray
    axis: FloatArray
    since_s: FloatArray
    start_dist_m: FloatArray
    cooldown_until_s: FloatArray
    activations: IntArray
    candidate_since_s: FloatArray
    window_start_s: FloatArray
    window_ref_m: FloatArray
    no_progress: BoolArray
    starts_m: FloatArray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    guide_m: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    guide_planned_s: float = -np.inf

    @classmethod
    def initial(cls, n: int, t_s: float = 0.0) -> EscapeState:
        return cls(
            active=np.zeros(n, dtype=bool),
            axis=np.zeros((n, 3)),
            since_s=np.full(n, -np.inf),
            start_dist_m=np.full(n, np.inf),
            cooldown_until_s=np.full(n, -np.inf),
            activations=np.zeros(n, dtype=np.int64),
            candidate_since_s=np.full(n, np.nan),
            window_start_s=np.full(n, float(t_s)),
            window_ref_m=np.full(n, np.nan),
            no_progress=np.zeros(n, dtype=bool),
        )

    def with_leader_axis(self, leader: int, axis: FloatArray, active: bool) -> EscapeState:
        """Copy with the leader's latched axis and active flag as heard from the bus."""
        ax = self.axis.copy()
        ax[leader] = axis
        act = self.active.copy()
        act[leader] = active
        return replace(self, axis=ax, active=act)


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One evaluation of the control law (eq. 17) for all N vehicles ((N, 3) in [m/s^2]).

    u:            saturated command (|u| <= a_max, direction kept)
    f_attract:    attraction to goal (target for the leader, slot for followers)
    f_repulse:    sum of obstacle repulsions (with the GNRON factor when on)
    f_formation:  sum of pairwise formation forces over graph edges (fading out as the leader
                  comes within d* of the target), plus the short-range repulsion between any
                  two vehicles (``avoidance``)
    f_escape:     rotating field (zero when inactive)
    f_damping:    -k_d v (leader) or -k_d (v - v_L) (followers)
    goal_m:       (N, 3) where each vehicle is pulled to [m]
    clearance_m:  (N,) surface clearance to the nearest obstacle, minus vehicle radius [m],
                  computed within the influence range P_o (inf when no ball is that close)
    neighbour_m:  (N,) distance to the nearest other vehicle [m]: exact for graph
                  neighbours and for any vehicle within ``avoid_scan_m`` (inf without any)
    escape:       the updated escape state
    Rows of absent vehicles are zero (distances inf) and their escape state is unchanged.
    """

    u: FloatArray
    f_attract: FloatArray
    f_repulse: FloatArray
    f_formation: FloatArray
    f_escape: FloatArray
    f_damping: FloatArray
    goal_m: FloatArray
    clearance_m: FloatArray
    neighbour_m: FloatArray
    escape: EscapeState
