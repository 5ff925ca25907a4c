# A U-shaped building whose courtyard opens north, away from the weighted strip south of it; the
# team starts north, so the straight line to the weighted area leads into the courtyard's dead end
# (issue 13). The building is taller than the flight altitude.
# Copy this file and edit it; `mbc-gcs validate FILE` checks it.
fileversion: 1
name: u-building
description: "A U-shaped building opening north; the weighted area lies south of it, the team starts north."

origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}

# The covered box [m], ENU from the origin: x east, y north, z up.
domain: {min: [0, 0, 0], max: [100, 90, 40]}

density:
  default: 1.0
  boxes:
    - {name: south strip, min: [0, 0, 0], max: [100, 20, 40], weight: 4.0}

# Buildings [m], ENU; taller than the 20 m flight altitude, so no agent can cover their footprint.
obstacles:
  - {name: u-base, min: [25, 20, 0], max: [75, 27, 30]}
  - {name: u-west, min: [25, 27, 0], max: [32, 65, 30]}
  - {name: u-east, min: [68, 27, 0], max: [75, 65, 30]}

agents:
  count: 6
  layout: {kind: grid, x: [38, 62], y: [70, 85], z: 0}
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
  min_separation_m: 4
  geofence: {min: [-3, -3, 0], max: [103, 93, 30]}
  geofence_margin_m: 1
  obstacle_margin_m: 1

timing: {iteration_period_s: 1.0, setpoint_rate_hz: 10}
end_action: land
