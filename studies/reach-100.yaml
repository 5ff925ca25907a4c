# What it takes to reach J/J_opt <= 1.02 at 100 agents (thesis setup, 3D): 2,000 iterations, so
# converged_iteration_2pct says how many it takes, for MBC with its defaults, without annealing,
# with random signs (K = 20) instead of the foldover codes, and capped Lloyd; each with step
# gains 1 and 1.9 (over-relaxation: a step past the implied target, still capped at 5 m); two
# seeds. 16 plans (about 15 minutes on 2 cores). Results in docs/scaling.md.
fileversion: 1
name: reach-100
description: "100 agents, thesis setup in 3D, 2,000 iterations: which gains, codes and annealing reach J/J_opt <= 1.02."
base: ../missions/9agents.yaml
runs: plan
grid:
  zip:
    controller.variant:      [mbc, mbc, mbc, lloyd]
    controller.anneal:       [{window: 10, threshold: 0.005, factor: 0.8}, null, {window: 10, threshold: 0.005, factor: 0.8}, null]
    controller.perturbation: [foldover, foldover, rademacher, foldover]
  controller.gains.step_gain: [1.0, 1.9]
  controller.seed: {range: [0, 2]}
set:
  agents.count: 100
  agents.layout.x: [73, 127]
  agents.layout.y: [0, 54]
  controller.grid_m: 1
  controller.dimension: 3
  controller.K: 20
  controller.iterations: 2000
