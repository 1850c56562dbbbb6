# The configuration that measured best on the long tail while holding nominal driving
# (benchmarks/results/efficacy-pretrain-dagger-pool.md, 3 training seeds, 3 rounds of 20 takeovers:
# 67% collected, 53% held-out, 897/900 nominal, against the default's 59%, 60% and 96.0%):
# a pre-stage with four times the demonstrations and DAgger (about four times its training),
# and the loop's gate showing the long-tail families non-inferior together.
#   corevla run --config configs/long-tail.yaml
learner: {demo_episodes: 480, dagger_rounds: 4, dagger_episodes: 120}
loop: {gate_pool_long_tail: true}
