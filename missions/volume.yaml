# Free volumetric coverage: J is the integral over the whole 200 m cube, so agents spread in
# three dimensions (no target altitude); MBC perturbs x, y and z. J is evaluated on a 4 m grid
# (125 000 cells); see docs/algorithm.md for its accuracy against a fine reference.
# Copy this file and edit it; `mbc-gcs validate FILE` checks it.
fileversion: 1
name: volume
description: "Free volumetric coverage: 9 agents spread through the whole 200 m cube."

# Where ENU (0, 0, 0) is on Earth; used when flying (each vehicle's NED frame is derived from it).
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}

# The covered box [m], ENU from the origin: x east, y north, z up.
domain: {min: [0, 0, 0], max: [200, 200, 200]}

# Uniform density (add weighted boxes under density.boxes for areas of interest).
density: {default: 1.0}

agents:
  count: 9
  layout: {kind: grid, x: [75, 125], y: [0, 25], z: 0}
  autopilot: px4                       # px4 | ardupilot
  url_template: "udp://127.0.0.1:{port}"   # {port} = base_port + index
  base_port: 14540

controller:
  variant: mbc          # bc | pbc | mbc | lloyd
  dimension: 3          # 3: climb and cover at once; 2: climb first, then planar MBC
  K: 20                 # virtual steps per iteration (foldover sets it: 2 x the code length)
  lambda: {schedule: flat}            # flat | geometric (rho) | linear
  gains: {a0: auto, alpha: 0.602, gamma: 0.101}   # step_gain, c0, A: per variant (below)
  iterations: 500
  seed: 1
  perturbation: foldover   # orthogonal sign codes, each virtual step then its reverse (rademacher: random signs)
  smoothing_mode: target
  step_cap_m: 5.0       # largest step per iteration [m]
  grid_m: 4.0           # J is evaluated on a 4 m grid (3D)
  # Left out, so each variant uses its own tuning (docs/algorithm.md, "Per-variant defaults"):
  # deadband_m, smoothing, anneal and gains.step_gain / c0 / A. MBC: deadband_m 0.1, smoothing 0,
  # anneal {window: 10, threshold: 0.005, factor: 0.8}, step_gain 1, c0 0.05, A 200.

altitude:
  policy: free          # free: volumetric coverage of the domain (no target altitude)

safety:
  min_separation_m: 5
  # The keep-in box; the starts at y = 0 sit on the domain's edge, so the fence is 10 m wider.
  geofence: {min: [-10, -10, 0], max: [210, 210, 205]}
  geofence_margin_m: 5
  obstacle_margin_m: 2

timing: {iteration_period_s: 1.0, setpoint_rate_hz: 10}
end_action: land        # land | hold | rtl
