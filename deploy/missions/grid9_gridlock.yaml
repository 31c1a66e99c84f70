# yaml-language-server: $schema=mission.schema.json
# A gridlock (issue 15): grid9's 3x3 formation from a random start in a 10 m box
# (bench/gridlock_search.py --mission grid9_gridlock --box 10 --seed 3 --tries 1
# --noise-seeds 3; bench/formation.py's grid9 case). Under the agents' own avoidance rule
# (rotate by at most 90 deg or stop) and the process swarm's sensing (noisy fixes at 1 Hz
# arriving late, second-hand positions from the neighbours' status) the team without swaps
# stalls with the formation error near 0.70 under every noise seed; with slot swaps on
# (this file) it gets out of the gridlock and converges (26-29 s in that model).
fileversion: 1
name: grid9_gridlock
fleet: demo
network:
  mode: peer
  multicast_scouting: false
  listen_base: tcp/127.0.0.1:7450
link:
  budget_bytes_per_s: 5000
formation:
  dim: 2
  shape: [[0, 0], [6, 0], [12, 0], [0, 6], [6, 6], [12, 6], [0, 12], [6, 12], [12, 12]]
  graph: [[0, 1], [1, 2], [3, 4], [4, 5], [6, 7], [7, 8],
          [0, 3], [3, 6], [1, 4], [4, 7], [2, 5], [5, 8],
          [0, 4], [1, 5], [3, 7], [4, 8]]
flight:
  altitude_m: 40
  max_speed_mps: 1.0
  safety_radius_m: 1.5
  mission_timeout_s: 200
  gridlock: true
vehicles:
  - {id: 0, camera: {mount: forward, rate_hz: 1}}
  - {id: 1, camera: {mount: forward, rate_hz: 1}}
  - {id: 2, camera: {mount: forward, rate_hz: 1}}
  - {id: 3, camera: {mount: forward, rate_hz: 1}}
  - {id: 4, camera: {mount: forward, rate_hz: 1}}
  - {id: 5, camera: {mount: forward, rate_hz: 1}}
  - {id: 6, camera: {mount: forward, rate_hz: 1}}
  - {id: 7, camera: {mount: forward, rate_hz: 1}}
  - {id: 8, camera: {mount: forward, rate_hz: 1}}
sim:
  world_seed: 2
  spawn: [[2.856492, 4.368105], [10.012745, 7.821620], [2.941286, 6.331269], [6.790513, 3.597389], [9.345772, 3.136720], [5.912282, 7.167402], [9.378378, 11.562673], [4.842012, 8.485472], [8.962160, 4.927207]]
  speed_factor: 1.0
  faults: []
