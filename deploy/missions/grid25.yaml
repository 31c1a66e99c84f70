# yaml-language-server: $schema=mission.schema.json
# 25 UAVs: a 5x5 square grid, 6 m spacing, from a line start, 20 m up, downward cameras at
# 1 Hz. Downward rather than grid9's forward cameras: the downward setup of
# bench/featurelink.py (20 m) fixes neighbours far better (success 0.96 vs 0.43, position
# error ~1 % vs ~6 %), and its front end is the native-grid one (~0.4x the forward camera's
# extraction CPU, bench/extract.py), which counts with 25 vision workers on two cores.
# 1 Hz (not triangle3's 2 Hz): 112 directed links' estimation on two shared cores.
# Sensing graph: the lattice (40 edges) plus the same diagonal per cell as grid9 (16),
# 56 edges, every agent with 2..6 neighbours (as in grid9, two corners have 2); the SDP of
# ground.gains designs gains for it (tests/deploy/test_mission_grid25.py; SCS ~2 CPU-s,
# Clarabel ~3.5 CPU-s on this 2-core machine).
# The line start puts 25 vehicles 4 m apart (96 m of line): graph neighbours start up to
# 24 m apart (a 20 m camera sees 40 x 30 m of ground), convergence takes longer than
# grid9's; the mission timeout is doubled.
fileversion: 1
name: grid25
fleet: demo
network:
  mode: peer
  multicast_scouting: false
  listen_base: tcp/127.0.0.1:7450
link:
  budget_bytes_per_s: 5000
formation:
  dim: 2
  shape: [[0, 0], [6, 0], [12, 0], [18, 0], [24, 0],
          [0, 6], [6, 6], [12, 6], [18, 6], [24, 6],
          [0, 12], [6, 12], [12, 12], [18, 12], [24, 12],
          [0, 18], [6, 18], [12, 18], [18, 18], [24, 18],
          [0, 24], [6, 24], [12, 24], [18, 24], [24, 24]]
  graph: [[0, 1], [1, 2], [2, 3], [3, 4], [5, 6], [6, 7], [7, 8], [8, 9],
          [10, 11], [11, 12], [12, 13], [13, 14], [15, 16], [16, 17], [17, 18], [18, 19],
          [20, 21], [21, 22], [22, 23], [23, 24],
          [0, 5], [5, 10], [10, 15], [15, 20], [1, 6], [6, 11], [11, 16], [16, 21],
          [2, 7], [7, 12], [12, 17], [17, 22], [3, 8], [8, 13], [13, 18], [18, 23],
          [4, 9], [9, 14], [14, 19], [19, 24],
          [0, 6], [1, 7], [2, 8], [3, 9], [5, 11], [6, 12], [7, 13], [8, 14],
          [10, 16], [11, 17], [12, 18], [13, 19], [15, 21], [16, 22], [17, 23], [18, 24]]
flight:
  altitude_m: 20
  max_speed_mps: 1.0
  safety_radius_m: 1.5
  mission_timeout_s: 400
vehicles:
  - {id: 0, camera: {mount: down, rate_hz: 1}}
  - {id: 1, camera: {mount: down, rate_hz: 1}}
  - {id: 2, camera: {mount: down, rate_hz: 1}}
  - {id: 3, camera: {mount: down, rate_hz: 1}}
  - {id: 4, camera: {mount: down, rate_hz: 1}}
  - {id: 5, camera: {mount: down, rate_hz: 1}}
  - {id: 6, camera: {mount: down, rate_hz: 1}}
  - {id: 7, camera: {mount: down, rate_hz: 1}}
  - {id: 8, camera: {mount: down, rate_hz: 1}}
  - {id: 9, camera: {mount: down, rate_hz: 1}}
  - {id: 10, camera: {mount: down, rate_hz: 1}}
  - {id: 11, camera: {mount: down, rate_hz: 1}}
  - {id: 12, camera: {mount: down, rate_hz: 1}}
  - {id: 13, camera: {mount: down, rate_hz: 1}}
  - {id: 14, camera: {mount: down, rate_hz: 1}}
  - {id: 15, camera: {mount: down, rate_hz: 1}}
  - {id: 16, camera: {mount: down, rate_hz: 1}}
  - {id: 17, camera: {mount: down, rate_hz: 1}}
  - {id: 18, camera: {mount: down, rate_hz: 1}}
  - {id: 19, camera: {mount: down, rate_hz: 1}}
  - {id: 20, camera: {mount: down, rate_hz: 1}}
  - {id: 21, camera: {mount: down, rate_hz: 1}}
  - {id: 22, camera: {mount: down, rate_hz: 1}}
  - {id: 23, camera: {mount: down, rate_hz: 1}}
  - {id: 24, camera: {mount: down, rate_hz: 1}}
sim:
  world_seed: 2
  spawn: line
  spawn_spacing_m: 4
  speed_factor: 1.0
  faults: []
