# 16-region Manhattan grid of the paper's case study (docs/model.md §7).
# Regions are numbered row by row 1..16 on a 4x4 grid, 4-neighbour adjacency.
name: manhattan16
sampling_time_s: 60          # T_s
max_run_min: 360             # a run stops when every vehicle has exited, at the latest here
region_defaults:
  length_km: 1.0             # L_r
  rho_c: 30.0                # critical density, veh/km
  rho_j: 130.0               # jam density, veh/km
  q_c: 1800.0                # critical flow, veh/h (v_f = 60 km/h, w = 18 km/h)
  b_max: 2000.0              # boundary (and entry) capacity, veh/h
  alpha: 0.25
  chargers: 50               # C_bar, veh
  queue: 10                  # Q_bar, veh
regions:
  - {id: 1}
  - {id: 2}
  - {id: 3}
  - {id: 4}
  - {id: 5}
  - {id: 6}
  - {id: 7}
  - {id: 8}
  - {id: 9}
  - {id: 10}
  - {id: 11}
  - {id: 12}
  - {id: 13}
  - {id: 14}
  - {id: 15}
  - {id: 16}
adjacency:   # undirected
  - [1, 2]
  - [2, 3]
  - [3, 4]
  - [5, 6]
  - [6, 7]
  - [7, 8]
  - [9, 10]
  - [10, 11]
  - [11, 12]
  - [13, 14]
  - [14, 15]
  - [15, 16]
  - [1, 5]
  - [5, 9]
  - [9, 13]
  - [2, 6]
  - [6, 10]
  - [10, 14]
  - [3, 7]
  - [7, 11]
  - [11, 15]
  - [4, 8]
  - [8, 12]
  - [12, 16]
origins: [1, 4, 11, 16]
destinations: [2, 8, 9, 14]
groups:                      # tau_l in sampling steps
  - {name: no_charging, charging_steps: 0, share: 0.8}
  - {name: ev_20min, charging_steps: 20, share: 0.1}
  - {name: ev_40min, charging_steps: 40, share: 0.1}
# 120 min of demand: ramp 0->peak over 0-30 min, peak 30-90, ramp down 90-120;
# mean_veh_per_h is the mean total rate over the 120 min. Each origin sends
# equally to the four destinations.
scenarios:
  light:    {profile: trapezoid, ramp_up_end_min: 30, plateau_end_min: 90, end_min: 120, mean_veh_per_h: 3000, od_split: uniform}
  moderate: {profile: trapezoid, ramp_up_end_min: 30, plateau_end_min: 90, end_min: 120, mean_veh_per_h: 4000, od_split: uniform}
  heavy:    {profile: trapezoid, ramp_up_end_min: 30, plateau_end_min: 90, end_min: 120, mean_veh_per_h: 5000, od_split: uniform}
default_scenario: heavy
