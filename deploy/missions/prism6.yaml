# yaml-language-server: $schema=mission.schema.json
# A 3-D formation (issue 15): 6 UAVs start on a line, all climb to 20 m, then the law
# separates them into two altitude layers 4 m apart and forms a triangular antiprism (an
# octahedron): vehicles 0, 2, 4 the lower triangle (side 8 m), 1, 3, 5 the upper one turned
# by 60 degrees, so that seen from above the team is a regular hexagon and no vehicle is
# right above another (a stacked prism cannot land: PX4's landing goes straight down, and
# in a first run the upper layer landed onto the lower one). Downward cameras only; each
# agent's vertical offsets come from its own altitude, the neighbours' reported altitudes
# and the camera's vertical baseline (agent.control.vertical). Sensing graph: both
# triangles and the hexagon's six edges between the layers (the octahedron; the two
# triangles with only three vertical edges cannot hold this shape).
fileversion: 1
name: prism6
fleet: demo
network:
  mode: peer
  multicast_scouting: false
  listen_base: tcp/127.0.0.1:7450
link:
  budget_bytes_per_s: 5000
formation:
  dim: 3
  shape: [[4.619, 0, 0], [2.309, 4, 4], [-2.309, 4, 0], [-4.619, 0, 4], [-2.309, -4, 0],
          [2.309, -4, 4]]
  graph: [[0, 2], [2, 4], [0, 4], [1, 3], [3, 5], [1, 5],
          [0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [0, 5]]
flight:
  altitude_m: 20
  max_speed_mps: 1.0
  safety_radius_m: 1.5
  mission_timeout_s: 300
vehicles:
  - {id: 0, camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
  - {id: 1, camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
  - {id: 2, camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
  - {id: 3, camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
  - {id: 4, camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
  - {id: 5, camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
sim:
  world_seed: 1
  spawn: line
  spawn_spacing_m: 4
  speed_factor: 1.0
  faults: []
