# Solve BipedalWalker-v3 in as few frames as possible: the reward options and the paper's
# hints (batch size, smaller learning rates) on top of +experiment=paper_normal_untuned
# (TD3's default hyperparameters for the keys it does not search).
# A trial is 40k agent steps (120k frames at action_repeat 3): about 15 min on one core.
#   tatd3 sweep sweeps/solve_fast.yaml n_trials=24 workers=2
study: solve_fast

objective:
  aggregate: frames_to_threshold  # env frames to the first eval >= 300 (fewer is better)
  threshold: 300
  frame_budget: 160000     # censored at the largest budget: 40k agent steps x action repeat 4
  direction: minimize

sampler:
  name: tpe
  seed: 0
  n_startup_trials: 8

pruner:
  name: median
  n_startup_trials: 4
  n_warmup_steps: 20000    # agent steps (60k frames): nothing walks before ~50k frames

seeds_per_trial: 1

base_overrides:
  - +experiment=paper_normal_untuned
  - train.max_episodes=null
  - train.total_steps=40000
  - tracking.video=false

params:
  env.fall_penalty: {type: categorical, choices: [-10.0, -30.0, -50.0, -100.0]}
  env.action_repeat: {type: categorical, choices: [2, 3, 4]}
  agent.batch_size: {type: categorical, choices: [128, 256, 512]}
  agent.actor_lr: {type: float, low: 1.0e-4, high: 2.0e-3, log: true}
  agent.critic_lr: {type: float, low: 1.0e-4, high: 2.0e-3, log: true}
  train.learning_starts: {type: categorical, choices: [1000, 5000]}
