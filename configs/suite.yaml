# The default suite of `corevla bench` and `corevla gate` (the defaults of orchestrator.bench.Suite;
# a test keeps the two equal). Every key is documented in docs/gate.md.
name: default
seed_set: gate
families: []
seeds: 30
gate:
  alpha: 0.05
  spending: pocock
  margins:
    success: 0.05
    driving_score: 0.05
  reject_margins: null
  nominal_margins:
    success: 0.02
    driving_score: 0.02
  nominal_reject_margins:
    success: 0.0
    driving_score: 0.02
  look_seeds: 20
  max_seeds: 60
  targets: []
  bootstrap: 2000
  pool_nominal: true
  pool_long_tail: false
  pooled_alpha_share: 0.5
  root_margin: 0.1
  bank_cases: 200
  bank_margin: 0.1
  bank_alpha_share: 0.25
  nominal_floor: 0.0
  census:
    seeds: 1000
    sample_seeds: 500
    score_below: 1.0
    importance:
      enabled: true
      epsilon: 0.3
      min_failures: 20
      min_gain: 2.0
      min_ess: 0.3
  floor_seeds: 300
