# reach-1024.yaml's open question: do the foldover codes, which reached J/J_opt <= 1.02 at 100
# agents (reach-100.yaml), do it at 1,024? Above 511 agents the codes give way to random signs
# unless the Hadamard order may reach 4,096 (3,072 coordinates in 3D): K = 8,192 virtual steps
# per iteration. MBC with gain 1.9 and no annealing, as at 100 agents. One plan; results in
# docs/scaling.md.
fileversion: 1
name: reach-1024-codes
description: "1,024 agents, thesis setup in 3D: MBC with the foldover codes at K = 8,192, gain 1.9, no annealing."
base: ../missions/9agents.yaml
runs: plan
grid:
  controller.perturbation: [foldover]
set:
  agents.count: 1024
  agents.layout.x: [7, 193]
  agents.layout.y: [0, 186]
  controller.grid_m: 0.5
  controller.dimension: 3
  controller.seed: 0
  controller.iterations: 1000
  controller.variant: mbc
  controller.max_hadamard_k: 4096
  controller.gains.step_gain: 1.9
  controller.anneal: null
