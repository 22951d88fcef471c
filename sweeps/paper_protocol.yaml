# The seed paper's own protocol as the objective: which hyperparameters give the best
# 100-episode training mean at episode 300 on BipedalWalker-v3 (paper_normal_untuned's env
# settings: actions repeated 3 frames, a fall scoring -10 for learning, true returns
# logged), 2 seeds per trial as members of one population, then validated against TD3's
# defaults on fresh seeds:
#   tatd3 sweep sweeps/paper_protocol.yaml population=8 n_trials=32   # the study as planned
#   tatd3 sweep sweeps/paper_protocol.yaml population=16 n_trials=8   # what ran, 2026-12-21
#   tatd3 best study=paper_protocol validate=true top=3 seeds=5 test_episodes=100 \
#     control=paper_normal_untuned train.eval_episodes=20
# Run on 2026-12-21 (docs/results.md, experiments/results/paper_protocol/): the control was
# the best trial; at the 30k rung most seeds were still falling (the 100-episode training
# mean lags the policy), but over the published full-length runs the order at 30k is
# mostly the final one's (experiments/results/rung_choice.csv: Spearman 0.76).
# Cost: a member's 300 episodes are about 60-70k agent steps once it walks (188k-214k frames
# at episode 300 in the published validation), fewer while it falls. The first rung is at
# 30k agent steps (90k frames): in the published future-work study the 10k-step rung was
# noise (every trial still falling; its order against 30k: Spearman -0.44 over the 14 trials
# that got there), while 15k and 20k against 30k gave +0.38 and +0.39, and 20k against 40k
# +0.77 (6 trials): experiments/results/future_work/trials.csv, FAIL rows left out.
study: paper_protocol

objective:
  aggregate: train_mean_at_episode   # the seed paper's measure
  episode: 300
  window: 100
  across_seeds: mean

sampler:
  name: tpe
  seed: 0
  n_startup_trials: 8      # a first population of 8 trials x 2 seeds is random

pruner:
  name: halving            # compares trials at the same rung, finished or not: fits lockstep
  min_resource: 30000      # agent steps (90k frames): the first rung where order means something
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

params:
  agent.actor_lr: {type: float, low: 1.0e-5, high: 3.0e-3, log: true}
  agent.critic_lr: {type: float, low: 1.0e-5, high: 3.0e-3, log: true}
  agent.batch_size: {type: categorical, choices: [64, 128, 256, 512]}  # 1024: 4x 256's update
  agent.noise_schedule: {type: categorical, choices: [constant, linear, exponential]}
  agent.exploration_noise: {type: float, low: 0.05, high: 0.5}
  agent.exploration_noise_final: {type: float, low: 0.02, high: 0.2}
  agent.noise_decay_steps: {type: int, low: 20000, high: 60000}
  train.learning_starts: {type: categorical, choices: [1000, 5000, 10000]}
  env.fall_penalty: {type: categorical, choices: [-10.0, -30.0, -100.0]}

# Trial 0 is a control: TD3's defaults, so that the study itself says whether anything it
# drew beat them on its own seeds (the final and noise-decay keys are unused with a constant
# schedule). Its learning_starts is 10000, not paper_normal_untuned's 5000: a slip made when
# the published study started (2026-12-21), kept so that this file is the study as it ran.
# The validation's control is paper_normal_untuned itself.
enqueue:
  - agent.actor_lr: 1.0e-3
    agent.critic_lr: 1.0e-3
    agent.batch_size: 256
    agent.noise_schedule: constant
    agent.exploration_noise: 0.1
    agent.exploration_noise_final: 0.1
    agent.noise_decay_steps: 20000
    train.learning_starts: 10000
    env.fall_penalty: -10.0
