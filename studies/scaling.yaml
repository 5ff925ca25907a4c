# The thesis's scalability study (its Tables 4.2 and 4.3: N = 4, 9, 16 in the 200 m box) taken to
# 100 agents: the same box, density and altitude target; BC, PBC, MBC and capped Lloyd; 2D and
# 3D; ten seeds; 500 iterations, every controller with its own defaults. 480 plans:
# `mbc-gcs sweep studies/scaling.yaml` (about 20 minutes on 2 cores). 256 and 1,024 agents are in
# scaling-large.yaml; the results and what they show are in docs/scaling.md.
#
# Starts: the thesis's 3 x 3 m block (x 75-125, y 0-25) up to 16 agents; from 36 on it cannot hold
# the team 5 m apart, so a square block 6 m apart, centred in x, from the south edge. J's grid is
# refined with the team (at least 400 cells per agent).
fileversion: 1
name: scaling
description: "MBC against BC, PBC and capped Lloyd from 4 to 100 agents, thesis setup (200 m box, 200 m target altitude), 2D and 3D, 10 seeds."
base: ../missions/9agents.yaml
runs: plan
grid:
  zip:
    agents.count:        [4, 9, 16, 36, 64, 100]
    agents.layout.x:     [[75, 125], [75, 125], [75, 125], [85, 115], [79, 121], [73, 127]]
    agents.layout.y:     [[0, 25], [0, 25], [0, 25], [0, 30], [0, 42], [0, 54]]
    controller.grid_m:   [2, 2, 2, 2, 2, 1]
  controller.variant: [bc, pbc, mbc, lloyd]
  controller.dimension: [2, 3]
  controller.seed: {range: [0, 10]}
set:
  controller.iterations: 500
