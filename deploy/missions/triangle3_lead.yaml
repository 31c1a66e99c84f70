# yaml-language-server: $schema=mission.schema.json
# Leader-follower (issue 15): triangle3, but vehicle 0 is the leader the operator steers.
# Once the triangle has formed, the ground plays the operator's script below to the leader
# (velocity in the leader's own frame, yaw rate clockwise +): 1 m/s ahead, a 90 deg right
# turn, 40 m, a 90 deg left turn, 27 m, stop -- about 165 m in 170 s. The followers keep the
# formation around the leader with the law (gains designed with the leader's row free) plus
# the leader's velocity fed forward hop by hop; the formation turns with the leader.
fileversion: 1
name: triangle3_lead
fleet: demo
network:
  mode: peer
  multicast_scouting: false
  listen_base: tcp/127.0.0.1:7450
link:
  budget_bytes_per_s: 5000
formation:
  dim: 2
  shape: [[0, 0], [6, 0], [3, 5.196]]
  graph: complete
  leader: 0
  #       t_s   fwd   right  yaw_dps
  steer: [[0,   0.0,  0.0,   0.0],
          [5,   1.0,  0.0,   0.0],
          [60,  1.0,  0.0,   0.0],
          [61,  1.0,  0.0,   5.0],
          [78,  1.0,  0.0,   5.0],
          [79,  1.0,  0.0,   0.0],
          [119, 1.0,  0.0,   0.0],
          [120, 1.0,  0.0,  -5.0],
          [137, 1.0,  0.0,  -5.0],
          [138, 1.0,  0.0,   0.0],
          [165, 1.0,  0.0,   0.0],
          [170, 0.0,  0.0,   0.0]]
flight:
  altitude_m: 20
  max_speed_mps: 2.0
  safety_radius_m: 1.5
  mission_timeout_s: 480
vehicles:
  - {id: 0, mavlink: "udpin://0.0.0.0:14540", camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
  - {id: 1, mavlink: "udpin://0.0.0.0:14541", camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
  - {id: 2, mavlink: "udpin://0.0.0.0:14542", camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
sim:
  world_seed: 1
  spawn: line
  spawn_spacing_m: 4
  speed_factor: 1.0
  faults: []
