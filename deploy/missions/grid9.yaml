# yaml-language-server: $schema=mission.schema.json
# The seed paper's second run: 9 UAVs start on a line, ascend 40 m, forward cameras only,
# and form a 3x3 square grid. Sensing graph: the lattice plus one diagonal per cell.
fileversion: 1
name: grid9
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
  spawn: line
  spawn_spacing_m: 4
  speed_factor: 1.0
  faults: []
