# A short run of the default case for a first look or a smoke test (about a minute):
# horizon 10, 30 steps.  Use as config/suite.params.yaml.
simulator:
  ros__parameters:
    scenario: heavy
    mode: lockstep
    lockstep_timeout_s: 60.0
    max_steps: 30
    forecast_steps: 60
    log_every: 5

coordinator:
  ros__parameters:
    horizon: 10
