# A wall across the field with one 6 m gap; the weighted (east) half lies behind it, the team
# starts west. Straight-line coverage parks the agents against the wall (issue 13); the way through
# the gap is what obstacle-aware coverage must find. The wall is taller than the flight altitude.
# Copy this file and edit it; `mbc-gcs validate FILE` checks it.
fileversion: 1
name: wall-gap
description: "A wall across a 100 m x 40 m field with a 6 m gap; the weighted half lies behind it."

origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}

# The covered box [m], ENU from the origin: x east, y north, z up.
domain: {min: [0, 0, 0], max: [100, 40, 40]}

density:
  default: 1.0
  boxes:
    - {name: east half, min: [52, 0, 0], max: [100, 40, 40], weight: 4.0}

# Buildings [m], ENU; taller than the 20 m flight altitude, so no agent can cover their footprint.
obstacles:
  - {name: wall-south, min: [48, 0, 0], max: [52, 17, 30]}
  - {name: wall-north, min: [48, 23, 0], max: [52, 40, 30]}

agents:
  count: 6
  layout: {kind: grid, x: [5, 25], y: [8, 32], z: 0}
  autopilot: px4
  url_template: "udp://127.0.0.1:{port}"
  base_port: 14540

controller:
  variant: mbc          # bc | pbc | mbc | lloyd (each with its own tuning: docs/algorithm.md)
  dimension: 3
  iterations: 300
  seed: 1
  step_cap_m: 5.0

altitude: {policy: target, target_m: 20}

safety:
  min_separation_m: 3
  geofence: {min: [-3, -3, 0], max: [103, 43, 30]}
  geofence_margin_m: 1
  obstacle_margin_m: 1

timing: {iteration_period_s: 1.0, setpoint_rate_hz: 10}
end_action: land
