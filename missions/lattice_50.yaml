# Fifty UAVs from the lattice generator: a triangular lattice of side 8 m behind the leader
# (rows 1-2-3-..., the paper's formation is its first two rows) between two balls.
schema_version: 1
name: lattice_50
description: Fifty UAVs on a generated triangular lattice through a gate of two balls.
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}   # PX4 SITL default, Zurich
vehicles:
  - {id: L, start_m: [0.0, 0.0, 30.0]}     # the followers F1..F49 start at their slots
leader: L
target_m: [250.0, 0.0, 30.0]
on_arrival: hold
formation:
  heading: start_to_target
  lattice: {shape: triangular, count: 50, side_m: 8.0}
obstacles:
  balls:
    - {center_m: [110.0, 42.0, 30.0], radius_m: 10.0}
    - {center_m: [150.0, -40.0, 30.0], radius_m: 8.0}
graph: {kind: nearest, k: 6}        # range-limited: six nearest slots and the leader
gains: {k_a: 10.0, k_t: 1.0, k_r: 500.0, k_e: 0.5, k_d: 1.5, p_o_m: 15.0, eta: 0.3, d_star_m: 6.0}
limits:
  v_max_m_s: 5.0
  a_max_m_s2: 6.0
  climb_m_s: 3.0
  descent_m_s: 2.0
  min_separation_m: 2.0
  vehicle_radius_m: 0.5
  geofence: {min_m: [-150.0, -150.0, 2.0], max_m: [400.0, 150.0, 120.0]}
escape: {method: rotating}
tolerances: {goal_radius_m: 1.0, goal_speed_m_s: 0.5, slot_tolerance_m: 0.5}
sim: {dt_s: 0.05, t_max_s: 200.0}
