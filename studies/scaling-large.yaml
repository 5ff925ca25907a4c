# The scalability study (scaling.yaml) at 256 and 1,024 agents: the same box, starts 6 m apart
# from the south edge, the four controllers, 2D and 3D, 500 iterations, ten seeds: 160 plans. A
# 1,024-agent MBC plan takes 8-17 minutes of a core here, so the whole study is many hours of 2
# cores (on a cluster: --scheduler). docs/scaling.md reports seed 0, run a slice at a time:
#   mbc-gcs sweep studies/scaling-large.yaml --resume --only controller.seed=0
# Results in docs/scaling.md.
fileversion: 1
name: scaling-large
description: "MBC against BC, PBC and capped Lloyd at 256 and 1,024 agents, thesis setup, 2D and 3D, 10 seeds."
base: ../missions/9agents.yaml
runs: plan
grid:
  zip:
    agents.count:        [256, 1024]
    agents.layout.x:     [[55, 145], [7, 193]]
    agents.layout.y:     [[0, 90], [0, 186]]
    controller.grid_m:   [1, 0.5]
  controller.variant: [bc, pbc, mbc, lloyd]
  controller.dimension: [2, 3]
  controller.seed: {range: [0, 10]}
set:
  controller.iterations: 500
  # as the rest of docs/scaling.md's tables planned (a 5 m step in any direction, before the
  # vehicle-aware caps): climb and descend at up to 5 m per 1 s iteration
  controller.speed_limits.up_m_s: 5
  controller.speed_limits.down_m_s: 5
