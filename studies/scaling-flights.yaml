# The scalability study flown: dry runs (simulated PX4 vehicles over real MAVLink on 127.0.0.1) of
# the thesis setup in 3D MBC from 4 to 100 vehicles, with no packet loss and with 20 % of the
# packets lost both ways, two seeds each. 20 flights, two at a time on 2 cores.
# Results in docs/scaling.md.
fileversion: 1
name: scaling-flights
description: "3D MBC dry runs, N = 4 to 100, 0 and 20 % packet loss, 2 seeds."
base: ../missions/9agents.yaml
runs: dry-run
grid:
  zip:
    agents.count:        [4, 9, 16, 36, 100]
    agents.layout.x:     [[75, 125], [75, 125], [75, 125], [85, 115], [73, 127]]
    agents.layout.y:     [[0, 25], [0, 25], [0, 25], [0, 30], [0, 54]]
    controller.grid_m:   [2, 2, 2, 2, 1]
  sim.packet_loss: [0.0, 0.2]
  controller.seed: {range: [0, 2]}
set:
  controller.iterations: 500
timeout_s: 1800
