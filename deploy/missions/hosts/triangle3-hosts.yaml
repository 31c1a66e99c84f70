# Host map of triangle3 over a star radio network (deploy.hosts): the base computer runs
# the router, the ground station, the simulator and the profiler; each vehicle computer
# runs its agent next to its PX4. `swarmsight deploy triangle3 --hosts triangle3-hosts`
# writes one bundle per host; `swarmsight launch triangle3 --hosts triangle3-hosts --netns`
# runs exactly this layout in network namespaces on one machine.
fileversion: 1
topology: router
prefix_len: 24
hosts:
  - {name: base, address: 192.168.50.1, runs: [router, ground, sim, profiler]}
  - {name: uav0, address: 192.168.50.10, runs: [vehicle-0]}
  - {name: uav1, address: 192.168.50.11, runs: [vehicle-1]}
  - {name: uav2, address: 192.168.50.12, runs: [vehicle-2]}
