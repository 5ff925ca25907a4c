# An L-shaped street between a block and the field's edges: the team starts at the west end of the
# northern arm; the weighted area is at the far end of the eastern arm, round the corner (issue 13).
# Copy this file and edit it; `mbc-gcs validate FILE` checks it.
fileversion: 1
name: l-street
description: 'An L-shaped street between two blocks: the team starts at the west end, the weighted
  area is down the east arm.'

origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}

# The covered box [m], ENU from the origin: x east, y north, z up.
domain: {min: [0, 0, 0], max: [80, 80, 40]}

density:
  default: 1.0
  boxes:
    - {name: south end, min: [60, 0, 0], max: [80, 20, 40], weight: 4.0}

# Buildings [m], ENU; taller than the 20 m flight altitude, so no agent can cover their footprint.
obstacles:
  - {name: block, min: [0, 0, 0], max: [58, 58, 35]}

agents:
  count: 4
  layout: {kind: grid, x: [4, 16], y: [64, 76], z: 0}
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
  geofence: {min: [-3, -3, 0], max: [83, 83, 30]}
  geofence_margin_m: 1
  obstacle_margin_m: 1

timing: {iteration_period_s: 1.0, setpoint_rate_hz: 10}
end_action: land
