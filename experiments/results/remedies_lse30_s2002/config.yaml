env:
  id: BipedalWalker-v3
  fall_penalty: -10.0
  reward_scale: 1.0
  action_repeat: 3
agent:
  n_actors: 2
  actor_lr: 0.001
  critic_lr: 0.001
  batch_size: 256
  buffer_size: 1000000
  exploration_noise: 0.1
  exploration_noise_final: 0.1
  noise_schedule: constant
  noise_decay_steps: 500000
  noise_type: gaussian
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
  precision: fp32
  n_step: 1
  critic_layer_norm: false
  critic_penultimate_norm: false
  critic_dropout: 0.0
train:
  total_steps: 150000
  max_episodes: 300
  learning_starts: 5000
  learning_starts_episodes: 30
  utd: 1
  eval_every: 5000
  eval_episodes: 10
  seed: 2002
  seeds: null
  workers: 1
  checkpoint_every: 20000
  keep_eval_policies: false
  threads: 1
  progress: false
  log_every: 1000
  schedule: []
tracking:
  enabled: true
  uri: sqlite:///runs/lse30_B.db
  experiment: tatd3
  video: true
  run_name: null
device: auto
resume: null
tags:
  group: paper_normal_untuned
population: []
