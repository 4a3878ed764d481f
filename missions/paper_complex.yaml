# The paper's Fig. 4 case: a complex static field of balls of several sizes and heights,
# with a concave cluster on the way (plain APF stalls in it, IAPF gets out).
schema_version: 1
name: paper_complex
description: Six UAVs through a complex static field of ball obstacles (paper Fig. 4).
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}   # PX4 SITL default, Zurich
vehicles:
  - {id: L,  start_m: [0.0, 0.0, 30.0]}
  - {id: F1, start_m: [-8.660254, -5.0, 30.0]}
  - {id: F2, start_m: [-8.660254, 5.0, 30.0]}
  - {id: F3, start_m: [-17.320508, -10.0, 30.0]}
  - {id: F4, start_m: [-17.320508, 0.0, 30.0]}
  - {id: F5, start_m: [-17.320508, 10.0, 30.0]}
leader: L
target_m: [220.0, 30.0, 35.0]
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
    - {center_m: [45.0, 4.0, 30.0], radius_m: 8.0}
    - {center_m: [80.0, -12.0, 34.0], radius_m: 9.0}
    - {center_m: [88.0, 22.0, 26.0], radius_m: 8.0}
    - {center_m: [120.0, 8.0, 36.0], radius_m: 10.0}
    - {center_m: [150.0, 32.0, 30.0], radius_m: 7.0}
    # a concave cluster (a cup of 15 balls facing the start) across the line at 70 %:
    # plain APF is trapped inside it, the rotating field leads the formation out and round
    - {center_m: [165.14, 11.12, 23.39], radius_m: 6.0}
    - {center_m: [167.32, 8.90, 33.76], radius_m: 6.0}
    - {center_m: [164.68, 11.06, 44.04], radius_m: 6.0}
    - {center_m: [168.31, 16.66, 23.48], radius_m: 6.0}
    - {center_m: [171.19, 15.67, 33.87], radius_m: 6.0}
    - {center_m: [167.85, 16.60, 44.12], radius_m: 6.0}
    - {center_m: [168.84, 23.02, 23.51], radius_m: 6.0}
    - {center_m: [171.83, 23.43, 33.91], radius_m: 6.0}
    - {center_m: [168.38, 22.96, 44.15], radius_m: 6.0}
    - {center_m: [166.63, 29.01, 23.48], radius_m: 6.0}
    - {center_m: [169.13, 30.74, 33.87], radius_m: 6.0}
    - {center_m: [166.17, 28.95, 44.12], radius_m: 6.0}
    - {center_m: [162.09, 33.50, 23.39], radius_m: 6.0}
    - {center_m: [163.60, 36.23, 33.76], radius_m: 6.0}
    - {center_m: [161.63, 33.44, 44.04], radius_m: 6.0}
graph: {kind: complete}
gains: {k_a: 10.0, k_t: 1.0, k_r: 500.0, k_e: 0.5, k_d: 1.5, p_o_m: 15.0, eta: 0.3, d_star_m: 6.0}
limits:
  v_max_m_s: 5.0
  a_max_m_s2: 6.0
  climb_m_s: 3.0
  descent_m_s: 2.0
  min_separation_m: 2.0
  vehicle_radius_m: 0.5
  geofence: {min_m: [-100.0, -100.0, 2.0], max_m: [320.0, 150.0, 120.0]}
escape: {method: rotating, guide: false}   # the paper's IAPF: the rotating field alone (guide: true flies round)
tolerances: {goal_radius_m: 1.0, goal_speed_m_s: 0.5, slot_tolerance_m: 0.5}
# dt 0.05 s (20 Hz, the companion's own control rate): same verdicts and metrics as 0.01 s
# (tests/core/test_simulator.py checks it); the step is still split near obstacles
sim: {dt_s: 0.05, t_max_s: 300.0}
