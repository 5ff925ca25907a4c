# What it takes at 1,024 agents (thesis setup in 3D, the scaling study's start block and 0.5 m
# grid), 1,000 iterations: capped Lloyd with step gains 1 and 1.9, and MBC with what reached
# J/J_opt <= 1.02 at 100 agents (reach-100.yaml: no annealing, step gain 1.9; above 511 agents the
# codes give way to random signs, K = 20). One seed: 3 plans (the MBC one takes about 15 minutes of
# a core). Results in docs/scaling.md.
fileversion: 1
name: reach-1024
description: "1,024 agents, thesis setup in 3D, 1,000 iterations: over-relaxed capped Lloyd and MBC without annealing."
base: ../missions/9agents.yaml
runs: plan
grid:
  zip:
    controller.variant:         [lloyd, lloyd, mbc]
    controller.gains.step_gain: [1.0, 1.9, 1.9]
    controller.anneal:          [null, null, null]
set:
  agents.count: 1024
  agents.layout.x: [7, 193]
  agents.layout.y: [0, 186]
  controller.grid_m: 0.5
  controller.dimension: 3
  controller.seed: 0
  controller.iterations: 1000
