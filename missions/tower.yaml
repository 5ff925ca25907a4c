# A researcher's own site: 6 quadrotors cover a 120 m x 80 m field from 40 m, around a 60 m
# tower (taller than the flight altitude: no agent may hover over it, so its footprint is not
# covered), with the north-east corner weighted four times (an area of interest).
# Compare the variants on it: `mbc-gcs compare --mission missions/tower.yaml --variants bc pbc mbc`.
fileversion: 1
name: tower
description: "6 agents, a 120 m x 80 m field at 40 m, a tower and a weighted corner."

origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}

# The covered box [m], ENU from the origin: x east, y north, z up.
domain: {min: [0, 0, 0], max: [120, 80, 60]}

# The north-east corner counts four times as much as the rest of the field. Under
# altitude.policy: target only a box's x and y matter (J covers the ground plane); its z range
# is ignored there and only counts under policy: free (volumetric coverage).
density:
  default: 1.0
  boxes:
    - {name: north-east corner, min: [90, 55, 0], max: [120, 80, 60], weight: 4.0}

obstacles:
  - {name: tower, min: [55, 35, 0], max: [65, 45, 60]}

agents:
  count: 6
  layout: {kind: grid, x: [10, 30], y: [5, 15], z: 0}
  autopilot: px4
  url_template: "udp://127.0.0.1:{port}"
  base_port: 14540

controller:
  variant: mbc          # bc | pbc | mbc | lloyd; deadband_m, smoothing, anneal and gains.step_gain /
                        # c0 / A are left out, so each variant takes its own tuning (docs/algorithm.md)
  dimension: 3
  iterations: 300
  seed: 1
  step_cap_m: 5.0

altitude:
  policy: target
  target_m: 40

safety:
  min_separation_m: 5
  geofence: {min: [-5, -5, 0], max: [125, 85, 50]}
  geofence_margin_m: 2
  obstacle_margin_m: 2

timing: {iteration_period_s: 1.0, setpoint_rate_hz: 10}
end_action: land
