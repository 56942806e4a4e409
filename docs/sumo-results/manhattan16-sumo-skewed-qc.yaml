# docs/sumo-results/manhattan16-sumo-skewed.yaml with the calibration's rule where no capacity was reached
# (docs/sumo.md, Capacities nobody reached): B_max = the region's q_c instead of an observed flow.
# Demand skewed to one destination, for the question whether demand management pays on this fit
# (docs/sumo.md, Better than wdm?): heavy, rush and jam with 60 % or 80 % of every origin's demand to
# destination 14 and the rest evenly to 2, 8 and 9.
# Network file with a triangular MFD per region fitted from uncontrolled SUMO runs (mfd_sim.sumo).
# loading levels ['x1', 'x3', 'x4 o16'], windows of 5 steps
# B_max the entry capacity measured past saturation: regions [1, 4, 11, 16]
# region 2: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to 2605 veh/h, a lower bound of the capacity)
# region 3: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to 2593 veh/h, a lower bound of the capacity)
# region 5: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to 2926 veh/h, a lower bound of the capacity)
# region 6: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to 1909 veh/h, a lower bound of the capacity)
# region 7: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to 2146 veh/h, a lower bound of the capacity)
# region 8: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to 2582 veh/h, a lower bound of the capacity)
# region 9: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to 1662 veh/h, a lower bound of the capacity)
# region 10: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to 2281 veh/h, a lower bound of the capacity)
# region 12: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to 1938 veh/h, a lower bound of the capacity)
# region 13: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to 1296 veh/h, a lower bound of the capacity)
# region 14: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to 1671 veh/h, a lower bound of the capacity)
# region 15: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to 2501 veh/h, a lower bound of the capacity)
# Reduced calibration of the default case, seed 0: levels 1 and 3 x heavy spread over every region and
# 4 x heavy with the origins 16 times as loaded, each cut at 90 steps (docs/sumo.md, Calibration);
# scenarios rush (1.5 x heavy) and jam (2 x heavy) added, as in config/manhattan16-sumo.yaml.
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
  length_km: 0.8453
  rho_c: 333.379
  rho_j: 1668.498
  q_c: 6701.4
  b_max: 6800.6
- id: 2
  length_km: 0.7944
  rho_c: 230.476
  rho_j: 876.61
  q_c: 5436.0
  b_max: 5436.0
- id: 3
  length_km: 0.7994
  rho_c: 240.041
  rho_j: 712.171
  q_c: 5496.6
  b_max: 5496.6
- id: 4
  length_km: 0.8393
  rho_c: 314.197
  rho_j: 1865.27
  q_c: 5990.4
  b_max: 6733.3
- id: 5
  length_km: 0.7909
  rho_c: 216.66
  rho_j: 3756.584
  q_c: 5332.8
  b_max: 5332.8
- id: 6
  length_km: 0.7907
  rho_c: 357.336
  rho_j: 1356.656
  q_c: 7573.8
  b_max: 7573.8
- id: 7
  length_km: 0.7978
  rho_c: 345.29
  rho_j: 1004.36
  q_c: 7686.0
  b_max: 7686.0
- id: 8
  length_km: 0.8037
  rho_c: 221.653
  rho_j: 671.424
  q_c: 5258.4
  b_max: 5258.4
- id: 9
  length_km: 0.78
  rho_c: 212.932
  rho_j: 566.215
  q_c: 5420.4
  b_max: 5420.4
- id: 10
  length_km: 0.8019
  rho_c: 371.125
  rho_j: 861.371
  q_c: 7813.2
  b_max: 7813.2
- id: 11
  length_km: 0.8259
  rho_c: 354.285
  rho_j: 2609.914
  q_c: 8001.0
  b_max: 7244.0
- id: 12
  length_km: 0.804
  rho_c: 218.612
  rho_j: 825.177
  q_c: 5223.0
  b_max: 5223.0
- id: 13
  length_km: 0.7414
  rho_c: 123.488
  rho_j: 386.357
  q_c: 3568.8
  b_max: 3568.8
- id: 14
  length_km: 0.7827
  rho_c: 216.263
  rho_j: 632.602
  q_c: 5128.8
  b_max: 5128.8
- id: 15
  length_km: 0.8029
  rho_c: 217.278
  rho_j: 698.417
  q_c: 5209.2
  b_max: 5209.2
- id: 16
  length_km: 0.8289
  rho_c: 279.909
  rho_j: 1938.914
  q_c: 5421.6
  b_max: 6198.0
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
  rush:
    profile: trapezoid
    ramp_up_end_min: 30
    plateau_end_min: 90
    end_min: 120
    mean_veh_per_h: 7500
    od_split: uniform
  jam:
    profile: trapezoid
    ramp_up_end_min: 30
    plateau_end_min: 90
    end_min: 120
    mean_veh_per_h: 10000
    od_split: uniform
  heavy_to14_60:
    profile: trapezoid
    ramp_up_end_min: 30
    plateau_end_min: 90
    end_min: 120
    mean_veh_per_h: 5000
    od_split:
    - - 0.0333333333
      - 0.0333333333
      - 0.0333333333
      - 0.15
    - - 0.0333333333
      - 0.0333333333
      - 0.0333333333
      - 0.15
    - - 0.0333333333
      - 0.0333333333
      - 0.0333333333
      - 0.15
    - - 0.0333333333
      - 0.0333333333
      - 0.0333333333
      - 0.15
  heavy_to14_80:
    profile: trapezoid
    ramp_up_end_min: 30
    plateau_end_min: 90
    end_min: 120
    mean_veh_per_h: 5000
    od_split:
    - - 0.0166666667
      - 0.0166666667
      - 0.0166666667
      - 0.2
    - - 0.0166666667
      - 0.0166666667
      - 0.0166666667
      - 0.2
    - - 0.0166666667
      - 0.0166666667
      - 0.0166666667
      - 0.2
    - - 0.0166666667
      - 0.0166666667
      - 0.0166666667
      - 0.2
  rush_to14_60:
    profile: trapezoid
    ramp_up_end_min: 30
    plateau_end_min: 90
    end_min: 120
    mean_veh_per_h: 7500
    od_split:
    - - 0.0333333333
      - 0.0333333333
      - 0.0333333333
      - 0.15
    - - 0.0333333333
      - 0.0333333333
      - 0.0333333333
      - 0.15
    - - 0.0333333333
      - 0.0333333333
      - 0.0333333333
      - 0.15
    - - 0.0333333333
      - 0.0333333333
      - 0.0333333333
      - 0.15
  jam_to14_60:
    profile: trapezoid
    ramp_up_end_min: 30
    plateau_end_min: 90
    end_min: 120
    mean_veh_per_h: 10000
    od_split:
    - - 0.0333333333
      - 0.0333333333
      - 0.0333333333
      - 0.15
    - - 0.0333333333
      - 0.0333333333
      - 0.0333333333
      - 0.15
    - - 0.0333333333
      - 0.0333333333
      - 0.0333333333
      - 0.15
    - - 0.0333333333
      - 0.0333333333
      - 0.0333333333
      - 0.15
default_scenario: heavy
