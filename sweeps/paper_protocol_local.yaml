# The seed paper's protocol again (the 100-episode training mean at episode 300 on
# BipedalWalker-v3, paper_normal_untuned's env settings, 2 seeds per trial in one
# population), searched near TD3's defaults. In the first study (sweeps/paper_protocol.yaml,
# 2026-12-21) all seven random draws over the wide space, lr down to 1e-5, batch 64 and
# fall -100 included, ended 160 or more below the defaults; this one asks whether a
# neighbour of the defaults beats them:
#   tatd3 sweep sweeps/paper_protocol_local.yaml population=16 n_trials=8
#   tatd3 best study=paper_protocol_local validate=true top=3 seeds=5 test_episodes=100 \
#     control=paper_normal_untuned train.eval_episodes=20
# The rung: experiments/results/rung_choice.csv ranks the 34 published full-length runs on
# these env settings by their training mean so far against their value at episode 300. At
# 30k agent steps (90k frames, median episode 253) the 100-episode mean gives Spearman 0.76
# and keeps 8 of the final top 11 in its top 11; at 20k (episode 187) 0.40 and 6; at 10k
# -0.57. So the first rung stays at 30k: the means there are still rising or falling, but
# their order is mostly the final one's.
study: paper_protocol_local

objective:
  aggregate: train_mean_at_episode   # the seed paper's measure
  episode: 300
  window: 100
  across_seeds: mean

sampler:
  name: tpe
  seed: 1
  n_startup_trials: 8      # one population of 8 trials x 2 seeds is random

pruner:
  name: halving            # compares every trial at the same rung: fits lockstep
  min_resource: 30000      # agent steps (90k frames): see the rung above
  reduction_factor: 3

seeds_per_trial: 2

base_overrides:
  - +experiment=paper_normal_untuned   # action repeat 3, fall -10, 300 episodes
  - train.max_episodes=300
  - train.total_steps=150000           # a cap the episode budget binds before
  - train.eval_every=5000              # 15k frames, the pruner's reports
  - train.eval_episodes=5
  - train.checkpoint_every=2500        # a killed worker's trials go on from here
  - agent.precision=auto               # bf16 where the CPU has bf16 instructions
  - tracking.video=false

# A factor of about 3 either side of TD3's defaults (lr 1e-3, batch 256, noise 0.1,
# 5000 random steps); the fall penalty stays at -10.
params:
  agent.actor_lr: {type: float, low: 3.0e-4, high: 3.0e-3, log: true}
  agent.critic_lr: {type: float, low: 3.0e-4, high: 3.0e-3, log: true}
  agent.batch_size: {type: categorical, choices: [128, 256, 512]}
  agent.noise_schedule: {type: categorical, choices: [constant, linear]}
  agent.exploration_noise: {type: float, low: 0.05, high: 0.3}
  agent.exploration_noise_final: {type: float, low: 0.02, high: 0.1}
  agent.noise_decay_steps: {type: int, low: 20000, high: 60000}
  train.learning_starts: {type: categorical, choices: [1000, 5000, 10000]}

# Trial 0 is the control: paper_normal_untuned as it is (the final and noise-decay keys are
# unused with a constant schedule). Enqueued as the study ran on 2026-12-21, so the pruner
# stopped it at 30k steps with the others; `control:` in its place (same keys, one mapping)
# runs it to the end, and is what a rerun should use.
enqueue:
  - agent.actor_lr: 1.0e-3
    agent.critic_lr: 1.0e-3
    agent.batch_size: 256
    agent.noise_schedule: constant
    agent.exploration_noise: 0.1
    agent.exploration_noise_final: 0.1
    agent.noise_decay_steps: 20000
    train.learning_starts: 5000
