# The thesis's scalability study (its Tables 4.2 and 4.3: N = 4, 9, 16 in the 200 m box) taken to
# 1,024 agents: the same box, density and altitude target; BC, PBC, MBC and capped Lloyd; 2D and
# 3D; ten seeds. 640 plans: `mbc-gcs sweep studies/scaling.yaml` (hours on 2 cores; a cluster with
# --scheduler). Its results and what they show go in docs/scaling.md (not run yet: issue 16).
#
# Starts: the thesis's 3 x 3 m block (x 75-125, y 0-25) up to 16 agents; from 36 on it cannot hold
# the team 5 m apart, so a square block 6 m apart, centred in x, from the south edge (1,024 agents:
# x 7-193, y 0-186). J's grid is refined with the team (about 150 cells per agent at 1,024 or more
# at smaller N).
fileversion: 1
name: scaling
description: "MBC against BC, PBC and capped Lloyd from 4 to 1,024 agents, thesis setup (200 m box, 200 m target altitude), 2D and 3D."
base: ../missions/9agents.yaml
runs: plan
grid:
  zip:
    agents.count:        [4, 9, 16, 36, 64, 100, 256, 1024]
    agents.layout.x:     [[75, 125], [75, 125], [75, 125], [85, 115], [79, 121], [73, 127], [55, 145], [7, 193]]
    agents.layout.y:     [[0, 25], [0, 25], [0, 25], [0, 30], [0, 42], [0, 54], [0, 90], [0, 186]]
    controller.grid_m:   [2, 2, 2, 2, 2, 1, 1, 0.5]
  controller.variant: [bc, pbc, mbc, lloyd]
  controller.dimension: [2, 3]
  controller.seed: {range: [0, 10]}
set:
  controller.iterations: 500
