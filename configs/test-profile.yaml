# A small profile of the loop, for tests and a quick look: a tiny pre-stage, one actor on two
# long-tail families, two takeovers a round, a gate of 10 highway-dense seeds (a census of 20). A round takes
# about half a minute on 2 cores (the bootstrap about twenty seconds).
#   corevla run --config configs/test-profile.yaml
actor: {count: 1, record: false}
scenarios: {mix: {cut-in: 1, stalled-reveal: 1}}
learner: {demo_episodes: 6, dagger_rounds: 1, dagger_episodes: 4, pretrain_epochs: 4, eval_seeds: 0,
          epochs: 4, retention_episodes: 4}
loop: {takeovers: 2, gate_families: [highway-dense], gate_look_seeds: 5, gate_max_seeds: 10, gate_census_seeds: 20}
