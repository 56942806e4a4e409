# Network file with a triangular MFD per region fitted from uncontrolled SUMO runs (mfd_sim.sumo).
# demand levels [1.0, 2.0, 3.0, 4.0], windows of 5 steps
# Scenarios rush (1.5 x heavy) and jam (2 x heavy): the congested SUMO cases (docs/sumo.md,
# "The congested case"); light, moderate and heavy as in manhattan16.yaml.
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
  length_km: 0.7499
  rho_c: 132.46
  rho_j: 1106.502
  q_c: 3648.0
  b_max: 1620.0
- id: 2
  length_km: 0.7784
  rho_c: 210.23
  rho_j: 1489.689
  q_c: 5295.0
  b_max: 1584.0
- id: 3
  length_km: 0.7791
  rho_c: 221.548
  rho_j: 1486.33
  q_c: 5184.0
  b_max: 1584.0
- id: 4
  length_km: 0.757
  rho_c: 136.064
  rho_j: 1011.618
  q_c: 3672.0
  b_max: 1632.0
- id: 5
  length_km: 0.7777
  rho_c: 211.619
  rho_j: 1461.589
  q_c: 5232.0
  b_max: 1596.0
- id: 6
  length_km: 0.7974
  rho_c: 305.48
  rho_j: 2340.092
  q_c: 7644.0
  b_max: 1812.0
- id: 7
  length_km: 0.7964
  rho_c: 325.864
  rho_j: 2398.951
  q_c: 7644.0
  b_max: 1908.0
- id: 8
  length_km: 0.7826
  rho_c: 267.408
  rho_j: 1748.596
  q_c: 5035.8
  b_max: 1524.0
- id: 9
  length_km: 0.777
  rho_c: 216.188
  rho_j: 1481.29
  q_c: 5436.0
  b_max: 1608.0
- id: 10
  length_km: 0.7998
  rho_c: 313.434
  rho_j: 2352.788
  q_c: 7788.0
  b_max: 1848.0
- id: 11
  length_km: 0.8043
  rho_c: 312.715
  rho_j: 2231.914
  q_c: 7380.0
  b_max: 1836.0
- id: 12
  length_km: 0.7873
  rho_c: 249.267
  rho_j: 1737.028
  q_c: 4884.0
  b_max: 1572.0
- id: 13
  length_km: 0.75
  rho_c: 139.485
  rho_j: 1063.369
  q_c: 3696.0
  b_max: 1632.0
- id: 14
  length_km: 0.7801
  rho_c: 203.66
  rho_j: 1370.988
  q_c: 5160.0
  b_max: 1596.0
- id: 15
  length_km: 0.7851
  rho_c: 216.857
  rho_j: 1576.568
  q_c: 5244.0
  b_max: 1572.0
- id: 16
  length_km: 0.7568
  rho_c: 136.915
  rho_j: 1317.917
  q_c: 3552.0
  b_max: 1608.0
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
default_scenario: heavy
