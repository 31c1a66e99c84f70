# yaml-language-server: $schema=mission.schema.json
# triangle3 with the feature stream as keyframes and tracked deltas (link.feature_wire: delta;
# issue 16: keyframe and delta sizes planned together). Otherwise identical to triangle3.yaml.
fileversion: 1
name: triangle3_delta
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
  shape: [[0, 0], [6, 0], [3, 5.196]]
  graph: complete
flight:
  altitude_m: 20
  max_speed_mps: 1.0
  safety_radius_m: 1.5
  mission_timeout_s: 240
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
