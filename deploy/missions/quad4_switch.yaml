# yaml-language-server: $schema=mission.schema.json
# Switching sensing graphs (issue 15): 4 UAVs, downward cameras, 20 m, an irregular
# quadrilateral. Links appear and disappear by the schedule below (seconds from the start
# of formation flight): the cycle 0-1-2-3 is always there, the diagonals take turns,
# (0, 2) in graph 0 and (1, 3) in graph 1, every 4 s. The gains are designed jointly for
# the family (switching.gains: joint); quad4_switch_single.yaml flies the same mission
# with the gains of the union graph only.
fileversion: 1
name: quad4_switch
fleet: demo
network:
  mode: peer
  multicast_scouting: false
  listen_base: tcp/127.0.0.1:7450
link:
  budget_bytes_per_s: 5000
formation:
  dim: 2
  shape: [[0, 0], [7, 0], [8, 6], [1, 5]]
  graph: complete
  switching:
    gains: joint
    graphs:
      - [[0, 1], [1, 2], [2, 3], [0, 3], [0, 2]]
      - [[0, 1], [1, 2], [2, 3], [0, 3], [1, 3]]
    schedule: [[0, 0], [4, 1], [8, 0], [12, 1], [16, 0], [20, 1], [24, 0], [28, 1],
               [32, 0], [36, 1], [40, 0], [44, 1], [48, 0], [52, 1], [56, 0], [60, 1],
               [64, 0], [68, 1], [72, 0], [76, 1], [80, 0], [84, 1], [88, 0], [92, 1],
               [96, 0], [100, 1], [104, 0], [108, 1], [112, 0], [116, 1]]
flight:
  altitude_m: 20
  max_speed_mps: 1.0
  safety_radius_m: 1.5
  mission_timeout_s: 240
vehicles:
  - {id: 0, camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
  - {id: 1, camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
  - {id: 2, camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
  - {id: 3, camera: {mount: down, width: 320, height: 240, hfov_deg: 90, rate_hz: 2}}
sim:
  world_seed: 1
  spawn: line
  spawn_spacing_m: 4
  speed_factor: 1.0
  faults: []
