# The paper's Fig. 3 case: leader, obstacle centre and target on one straight line.
# Plain APF (escape: none) stalls in front of the ball; the rotating field (IAPF) gets round.
schema_version: 1
name: paper_local_minimum
description: Six UAVs, one ball exactly on the start-target line (paper Fig. 3).
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}   # PX4 SITL default, Zurich
vehicles:
  - {id: L,  start_m: [0.0, 0.0, 30.0]}
  - {id: F1, start_m: [-8.660254, -5.0, 30.0]}
  - {id: F2, start_m: [-8.660254, 5.0, 30.0]}
  - {id: F3, start_m: [-17.320508, -10.0, 30.0]}
  - {id: F4, start_m: [-17.320508, 0.0, 30.0]}
  - {id: F5, start_m: [-17.320508, 10.0, 30.0]}
leader: L
target_m: [160.0, 0.0, 30.0]
on_arrival: hold
formation:
  heading: start_to_target
  slots:                           # the paper's d and theta; bearing = theta / 2 (DESIGN.md 3)
    - {vehicle: F1, distance_m: 10.0, bearing_deg: 30.0}
    - {vehicle: F2, distance_m: 10.0, bearing_deg: -30.0}
    - {vehicle: F3, distance_m: 20.0, bearing_deg: 30.0}
    - {vehicle: F4, distance_m: 17.320508, bearing_deg: 0.0}
    - {vehicle: F5, distance_m: 20.0, bearing_deg: -30.0}
obstacles:
  balls:
    - {center_m: [70.0, 0.0, 30.0], radius_m: 10.0}
graph: {kind: complete}
gains: {k_a: 10.0, k_t: 1.0, k_r: 500.0, k_e: 0.5, k_d: 1.5, p_o_m: 15.0, eta: 0.3, d_star_m: 6.0}
limits:
  v_max_m_s: 5.0
  a_max_m_s2: 6.0
  climb_m_s: 3.0
  descent_m_s: 2.0
  min_separation_m: 2.0
  vehicle_radius_m: 0.5
  geofence: {min_m: [-100.0, -100.0, 2.0], max_m: [300.0, 100.0, 120.0]}
escape: {method: rotating, guide: false}   # the paper's IAPF: the rotating field alone (guide: true flies round)
tolerances: {goal_radius_m: 1.0, goal_speed_m_s: 0.5, slot_tolerance_m: 0.5}
# dt 0.05 s (20 Hz, the companion's own control rate): same verdicts and metrics as 0.01 s
# (tests/core/test_simulator.py checks it); the step is still split near obstacles
sim: {dt_s: 0.05, t_max_s: 200.0, stall_stop_s: 15.0}   # plain APF: stopped 15 s in front of the ball = stalled
