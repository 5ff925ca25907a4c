# Volumetric coverage (altitude policy free) across a 15 m wall that spans the field: the weighted
# half lies behind it and the team starts in front. The only way is over the wall, so J measures
# distance along paths over it (the geodesic metric in space, docs/algorithm.md section 6).
# Copy this file and edit it; `mbc-gcs validate FILE` checks it.
fileversion: 1
name: wall-volume
description: "Volumetric coverage of a 60 m x 40 m x 30 m box across a 15 m wall; the weighted half lies behind it."
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
domain: {min: [0, 0, 0], max: [60, 40, 30]}
density:
  default: 1.0
  boxes:
    - {name: east half, min: [32, 0, 0], max: [60, 40, 30], weight: 4.0}
obstacles:
  - {name: wall, min: [28, 0, 0], max: [32, 40, 15]}
agents:
  count: 6
  layout: {kind: grid, x: [5, 20], y: [8, 32], z: 0}
  autopilot: px4
  url_template: "udp://127.0.0.1:{port}"
  base_port: 14540
controller:
  variant: mbc
  dimension: 3
  iterations: 300
  seed: 1
  step_cap_m: 5.0
  grid_m: 2.0           # J on a 2 m grid (3D): 9,000 cells
altitude: {policy: free}
safety:
  min_separation_m: 3
  geofence: {min: [-3, -3, 0], max: [63, 43, 33]}
  geofence_margin_m: 1
  obstacle_margin_m: 1
timing: {iteration_period_s: 1.0, setpoint_rate_hz: 10}
end_action: land
