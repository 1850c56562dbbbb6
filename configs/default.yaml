# The embedded default: what `corevla run` uses without --config. Every key is documented in docs/configuration.md.
run:
  name: default
  workdir: corevla-work
  seed: 0
  serial: false
zenoh:
  prefix: corevla
  listen:
  - tcp/127.0.0.1:0
  connect: []
  scouting: false
  tls:
    root_ca: null
    cert: null
    key: null
    mtls: false
    verify_name: true
  user: null
  password_env: COREVLA_ZENOH_PASSWORD
  users_file: null
  acl: true
scenarios:
  extra: []
  mix: {}
  fast_road: true
  observation:
    vehicles: 8
    frames: 5
    range_m: 150.0
    occlusion: true
    ego_target_speed: false
detectors:
  collision:
    enabled: true
  offroad:
    enabled: true
  deadlock:
    enabled: true
    speed: 0.5
    duration: 8.0
    open_road_duration: 16.0
    lookahead: 40.0
  near_miss:
    enabled: true
    ttc: 1.0
    gap: 2.0
  uncertainty:
    enabled: false
    entropy: 1.2
actor:
  count: 2
  episodes: 3
  policy: idm
  seed_set: collection
  record: true
  record_writer: true
  max_steps: null
registry:
  backend: sqlite
  postgres:
    url: null
    password_env: COREVLA_PG_PASSWORD
    db_schema: corevla_registry
    pool_size: 8
  blobs: local
  s3:
    bucket: null
    prefix: corevla/
    endpoint_url: null
    region: null
  root: null
  model: policy
  keep_days: 30.0
  timeout: 10.0
  chunk_kib: 1024
queue:
  backend: sqlite
  postgres:
    url: null
    password_env: COREVLA_PG_PASSWORD
    db_schema: corevla_queue
    pool_size: 8
  path: null
  lease_s: 60.0
  max_attempts: 3
  takeover_before_s: 3.0
  budget_human: null
  budget_oracle: null
  submit: true
  flush_s: 10.0
  timeout: 10.0
takeover:
  workers: 1
  horizon: 16
  earlier_s: 2.0
  max_tries: 4
  idle_poll_s: 1.0
  wait_s: 120.0
learner:
  device: cpu
  seed: 0
  processes: 2
  threads: 2
  batch_size: 256
  curves: auto
  pretrain_expert: idm
  demo_episodes: 120
  dagger_rounds: 2
  dagger_episodes: 60
  pretrain_epochs: 12
  pretrain_lr: 0.001
  holdout: 0.1
  eval_seeds: 20
  method: dpo
  base: '@champion'
  loss: sigmoid
  beta: 0.1
  label_smoothing: 0.0
  anchor: 1.0
  kl: 1.0
  epochs: 20
  steps_per_takeover: 0.5
  lr: 0.0003
  max_grad_norm: 1.0
  trajectory_pairs: true
  failure_window: 2
  failure_window_weight: 0.0
  aggregate: true
  retention_episodes: 16
  trigger_takeovers: 8
  poll_s: 5.0
loop:
  rounds: 1
  takeovers: 8
  collect_s: 900.0
  bootstrap: true
  refine_from: champion
  gate_families: []
  gate_look_seeds: 20
  gate_pool_long_tail: false
  gate_nominal_floor: 0.0
  gate_floor_seeds: 300
  pause_actors: true
  gate_census_seeds: 1000
  gate_max_seeds: 40
  hang_s: 300.0
  restart_max_s: 30.0
rerun:
  url: ''
  actors: 1
  recording: ''
