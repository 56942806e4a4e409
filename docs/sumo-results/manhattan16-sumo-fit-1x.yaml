# Network file with a triangular MFD per region fitted from uncontrolled SUMO runs (mfd_sim.sumo).
# demand levels [1.0], windows of 5 steps
# region 1: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 2: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 3: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 4: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 5: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 6: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 7: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 8: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 9: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 10: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 11: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 12: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 13: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 14: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 15: never congested; rho_J kept at the source ratio rho_J/rho_c
# region 16: never congested; rho_J kept at the source ratio rho_J/rho_c
name: manhattan16-sumo
sampling_time_s: 60
max_run_min: 360
region_defaults:
  length_km: 1.0
  rho_c: 30.0
  rho_j: 130.0
  q_c: 1800.0
  b_max: 2000.0
  alpha: 0.25
  chargers: 50
  queue: 10
regions:
- id: 1
  length_km: 0.8075
  rho_c: 34.943
  rho_j: 151.418
  q_c: 1081.2
  b_max: 444.0
- id: 2
  length_km: 0.8203
  rho_c: 50.037
  rho_j: 216.829
  q_c: 1502.4
  b_max: 462.6
- id: 3
  length_km: 0.8215
  rho_c: 52.017
  rho_j: 225.408
  q_c: 1488.0
  b_max: 439.8
- id: 4
  length_km: 0.8234
  rho_c: 34.073
  rho_j: 147.651
  q_c: 1069.2
  b_max: 456.0
- id: 5
  length_km: 0.827
  rho_c: 53.311
  rho_j: 231.013
  q_c: 1501.2
  b_max: 432.0
- id: 6
  length_km: 0.8391
  rho_c: 81.652
  rho_j: 353.825
  q_c: 2247.6
  b_max: 588.0
- id: 7
  length_km: 0.8386
  rho_c: 81.329
  rho_j: 352.425
  q_c: 2223.6
  b_max: 530.4
- id: 8
  length_km: 0.8254
  rho_c: 54.651
  rho_j: 236.823
  q_c: 1526.4
  b_max: 444.0
- id: 9
  length_km: 0.8161
  rho_c: 54.616
  rho_j: 236.669
  q_c: 1542.6
  b_max: 444.0
- id: 10
  length_km: 0.8436
  rho_c: 81.595
  rho_j: 353.579
  q_c: 2243.4
  b_max: 577.2
- id: 11
  length_km: 0.8458
  rho_c: 85.519
  rho_j: 370.584
  q_c: 2311.2
  b_max: 564.0
- id: 12
  length_km: 0.8337
  rho_c: 52.245
  rho_j: 226.396
  q_c: 1538.4
  b_max: 457.2
- id: 13
  length_km: 0.7995
  rho_c: 34.825
  rho_j: 150.909
  q_c: 1082.4
  b_max: 474.6
- id: 14
  length_km: 0.8231
  rho_c: 51.796
  rho_j: 224.451
  q_c: 1483.8
  b_max: 456.0
- id: 15
  length_km: 0.829
  rho_c: 49.802
  rho_j: 215.81
  q_c: 1477.2
  b_max: 444.0
- id: 16
  length_km: 0.8287
  rho_c: 33.953
  rho_j: 147.13
  q_c: 1063.8
  b_max: 450.6
adjacency:
- - 1
  - 2
- - 2
  - 3
- - 3
  - 4
- - 5
  - 6
- - 6
  - 7
- - 7
  - 8
- - 9
  - 10
- - 10
  - 11
- - 11
  - 12
- - 13
  - 14
- - 14
  - 15
- - 15
  - 16
- - 1
  - 5
- - 5
  - 9
- - 9
  - 13
- - 2
  - 6
- - 6
  - 10
- - 10
  - 14
- - 3
  - 7
- - 7
  - 11
- - 11
  - 15
- - 4
  - 8
- - 8
  - 12
- - 12
  - 16
origins:
- 1
- 4
- 11
- 16
destinations:
- 2
- 8
- 9
- 14
groups:
- name: no_charging
  charging_steps: 0
  share: 0.8
- name: ev_20min
  charging_steps: 20
  share: 0.1
- name: ev_40min
  charging_steps: 40
  share: 0.1
scenarios:
  light:
    profile: trapezoid
    ramp_up_end_min: 30
    plateau_end_min: 90
    end_min: 120
    mean_veh_per_h: 3000
    od_split: uniform
  moderate:
    profile: trapezoid
    ramp_up_end_min: 30
    plateau_end_min: 90
    end_min: 120
    mean_veh_per_h: 4000
    od_split: uniform
  heavy:
    profile: trapezoid
    ramp_up_end_min: 30
    plateau_end_min: 90
    end_min: 120
    mean_veh_per_h: 5000
    od_split: uniform
default_scenario: heavy
