# The four controllers on the thesis setup, three team sizes, five seeds: 60 plans.
# `mbc-gcs sweep studies/variants.yaml` (a few minutes on 2 cores); docs/sweep.md explains the format.
fileversion: 1
name: variants
description: "BC, PBC, MBC and capped Lloyd on the thesis setup (3D, 200 m), N = 4, 9, 16, seeds 0-4."
base: ../missions/9agents.yaml
runs: plan
grid:
  agents.count: [4, 9, 16]
  controller.variant: [bc, pbc, mbc, lloyd]
  controller.seed: {range: [0, 5]}
set:
  controller.iterations: 300
  controller.grid_m: 4.0
