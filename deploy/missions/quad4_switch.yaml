# yaml-language-server: $schema=mission.schema.json
# Switching sensing graphs (issue 15): 4 UAVs, downward cameras, 25 m, an irregular
# quadrilateral. Links appear and disappear by the schedule below (seconds from the start
# of formation flight): the cycle 0-1-2-3 is always there, the diagonals take turns,
# (0, 2) in graph 0 and (1, 3) in graph 1, every 1 s (the formation takes ~8 s to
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
    schedule: [[0, 0], [1, 1], [2, 0], [3, 1], [4, 0], [5, 1], [6, 0], [7, 1], [8, 0], [9, 1],
               [10, 0], [11, 1], [12, 0], [13, 1], [14, 0], [15, 1], [16, 0], [17, 1], [18, 0],
               [19, 1], [20, 0], [21, 1], [22, 0], [23, 1], [24, 0], [25, 1], [26, 0], [27, 1],
               [28, 0], [29, 1], [30, 0], [31, 1], [32, 0], [33, 1], [34, 0], [35, 1], [36, 0],
               [37, 1], [38, 0], [39, 1], [40, 0], [41, 1], [42, 0], [43, 1], [44, 0], [45, 1],
               [46, 0], [47, 1], [48, 0], [49, 1], [50, 0], [51, 1], [52, 0], [53, 1], [54, 0],
               [55, 1], [56, 0], [57, 1], [58, 0], [59, 1], [60, 0], [61, 1], [62, 0], [63, 1],
               [64, 0], [65, 1], [66, 0], [67, 1], [68, 0], [69, 1], [70, 0], [71, 1], [72, 0],
               [73, 1], [74, 0], [75, 1], [76, 0], [77, 1], [78, 0], [79, 1], [80, 0], [81, 1],
               [82, 0], [83, 1], [84, 0], [85, 1], [86, 0], [87, 1], [88, 0], [89, 1], [90, 0],
               [91, 1], [92, 0], [93, 1], [94, 0], [95, 1], [96, 0], [97, 1], [98, 0], [99, 1],
               [100, 0], [101, 1], [102, 0], [103, 1], [104, 0], [105, 1], [106, 0], [107, 1],
               [108, 0], [109, 1], [110, 0], [111, 1], [112, 0], [113, 1], [114, 0], [115, 1],
               [116, 0], [117, 1], [118, 0], [119, 1]]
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
