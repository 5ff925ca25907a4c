# Four buildings in a row across the field with 6 m gaps between them; the team starts south, the
# weighted strip is north, behind the row (issue 13). The buildings are taller than the flight altitude.
# Copy this file and edit it; `mbc-gcs validate FILE` checks it.
fileversion: 1
name: row
description: "Four buildings in a row with narrow gaps between them; the team starts south, the weighted area is north."

origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}

# The covered box [m], ENU from the origin: x east, y north, z up.
domain: {min: [0, 0, 0], max: [120, 60, 40]}

density:
  default: 1.0
  boxes:
    - {name: north strip, min: [0, 45, 0], max: [120, 60, 40], weight: 4.0}

# Buildings [m], ENU; taller than the 20 m flight altitude, so no agent can cover their footprint.
obstacles:
  - {name: b1, min: [5, 25, 0], max: [28, 35, 30]}
  - {name: b2, min: [34, 25, 0], max: [57, 35, 30]}
  - {name: b3, min: [63, 25, 0], max: [86, 35, 30]}
  - {name: b4, min: [92, 25, 0], max: [115, 35, 30]}

agents:
  count: 8
  layout: {kind: grid, x: [30, 90], y: [3, 12], z: 0}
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
  geofence: {min: [-3, -3, 0], max: [123, 63, 30]}
  geofence_margin_m: 1
  obstacle_margin_m: 1

timing: {iteration_period_s: 1.0, setpoint_rate_hz: 10}
end_action: land
