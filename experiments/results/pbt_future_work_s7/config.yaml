env:
  id: BipedalWalker-v3
  fall_penalty: -10.0
  reward_scale: 1.0
  action_repeat: 3
agent:
  n_actors: 2
  actor_lr: 0.00016859694321628155
  critic_lr: 0.00020472449270849755
  batch_size: 1024
  buffer_size: 1000000
  exploration_noise: 0.43409217946209006
  exploration_noise_final: 0.1
  noise_schedule: constant
  noise_decay_steps: 500000
  policy_noise: 0.2
  noise_clip: 0.5
  policy_delay: 2
  tau: 0.005
  gamma: 0.99
  hidden_sizes:
  - 400
  - 300
  actor_q: min
  action_selection: mean
  lr_schedule: constant
  precision: bf16
train:
  total_steps: 40000
  max_episodes: null
  learning_starts: 5000
  utd: 1
  eval_every: 5000
  eval_episodes: 20
  seed: 7
  seeds: null
  checkpoint_every: 5000
  keep_eval_policies: false
  threads: 2
  progress: false
  log_every: 1000
  schedule: []
tracking:
  enabled: true
  uri: sqlite:////work/main/runs/study/mlflow.db
  experiment: tatd3
  video: false
  run_name: null
device: auto
resume: null
tags:
  group: paper_normal
population: []
