# yaml-language-server: $schema=mission.schema.json
# grid9 with the feature stream as keyframes and tracked deltas (link.feature_wire: delta;
# issue 16: keyframe and delta sizes planned together). Otherwise identical to grid9.yaml.
fileversion: 1
name: grid9_delta
fleet: demo
network:
  mode: peer
  multicast_scouting: false
  listen_base: tcp/127.0.0.1:7450
link:
  budget_bytes_per_s: 5000
  feature_wire: delta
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
