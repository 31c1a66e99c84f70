# yaml-language-server: $schema=mission.schema.json
# Switching sensing graphs (issue 15): 4 UAVs, downward cameras, 25 m, an irregular
# quadrilateral. Links appear and disappear by the schedule below (seconds from the start
# of formation flight): the cycle 0-1-2-3 is always there, the diagonals take turns,
# (0, 2) in graph 0 and (1, 3) in graph 1, every 1.5 s (the formation takes ~10 s to
# converge from the line start: at least 5 switches while it forms). The gains are designed jointly for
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
  shape: [[0, 0], [11.2, 0], [12.8, 9.6], [1.6, 8]]
  graph: complete
  switching:
    gains: joint
    graphs:
      - [[0, 1], [1, 2], [2, 3], [0, 3], [0, 2]]
      - [[0, 1], [1, 2], [2, 3], [0, 3], [1, 3]]
    schedule: [[0, 0], [1.5, 1], [3, 0], [4.5, 1], [6, 0], [7.5, 1], [9, 0], [10.5, 1], [12, 0],
               [13.5, 1], [15, 0], [16.5, 1], [18, 0], [19.5, 1], [21, 0], [22.5, 1], [24, 0],
               [25.5, 1], [27, 0], [28.5, 1], [30, 0], [31.5, 1], [33, 0], [34.5, 1], [36, 0],
               [37.5, 1], [39, 0], [40.5, 1], [42, 0], [43.5, 1], [45, 0], [46.5, 1], [48, 0],
               [49.5, 1], [51, 0], [52.5, 1], [54, 0], [55.5, 1], [57, 0], [58.5, 1], [60, 0],
               [61.5, 1], [63, 0], [64.5, 1], [66, 0], [67.5, 1], [69, 0], [70.5, 1], [72, 0],
               [73.5, 1], [75, 0], [76.5, 1], [78, 0], [79.5, 1], [81, 0], [82.5, 1], [84, 0],
               [85.5, 1], [87, 0], [88.5, 1], [90, 0], [91.5, 1], [93, 0], [94.5, 1], [96, 0],
               [97.5, 1], [99, 0], [100.5, 1], [102, 0], [103.5, 1], [105, 0], [106.5, 1],
               [108, 0], [109.5, 1], [111, 0], [112.5, 1], [114, 0], [115.5, 1], [117, 0],
               [118.5, 1]]
flight:
  altitude_m: 25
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
