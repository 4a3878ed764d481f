# A small, quick mission: three vehicles, one ball slightly off the line. Also flown on the
# emulator by `iapf run missions/demo.yaml`; speeds and distances are kept modest.
schema_version: 1
name: demo
description: Leader and two followers in a V pass one ball on the way to the target.
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}   # PX4 SITL default, Zurich
vehicles:
  - {id: L,  start_m: [0.0, 0.0, 15.0]}
  - {id: F1, start_m: [-6.928203, -4.0, 15.0]}
  - {id: F2, start_m: [-6.928203, 4.0, 15.0]}
leader: L
target_m: [80.0, 0.0, 15.0]
on_arrival: hold
formation:
  heading: start_to_target
  slots:
    - {vehicle: F1, distance_m: 8.0, bearing_deg: 30.0}
    - {vehicle: F2, distance_m: 8.0, bearing_deg: -30.0}
obstacles:
  balls:
    - {center_m: [40.0, 3.0, 15.0], radius_m: 5.0}
graph: {kind: complete}
gains: {k_a: 10.0, k_t: 1.0, k_r: 500.0, k_e: 0.5, k_d: 1.5, p_o_m: 12.0, eta: 0.3, d_star_m: 5.0}
limits:
  v_max_m_s: 5.0
  a_max_m_s2: 4.0
  climb_m_s: 2.0
  descent_m_s: 1.5
  min_separation_m: 2.0
  vehicle_radius_m: 0.5
  geofence: {min_m: [-50.0, -50.0, 2.0], max_m: [150.0, 50.0, 60.0]}
escape: {method: rotating}
tolerances: {goal_radius_m: 1.0, goal_speed_m_s: 0.5, slot_tolerance_m: 0.5}
sim: {dt_s: 0.01, t_max_s: 120.0}
