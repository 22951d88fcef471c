# Everything the platform can tune: future_work's space plus TD3's other knobs, network
# width, the reward options and the noise and learning-rate schedules.
#   tatd3 sweep sweeps/full.yaml n_trials=100 workers=2
study: full

objective:
  metric: eval/mean
  aggregate: last_k_mean
  k: 3
  direction: maximize

sampler:
  name: tpe
  seed: 0
  n_startup_trials: 16
  multivariate: true

pruner:
  name: hyperband
  min_resource: 20000
  reduction_factor: 3

seeds_per_trial: 1

base_overrides:
  - train.total_steps=150000
  - train.eval_every=10000
  - train.eval_episodes=5
  - tracking.video=false

params:
  agent.actor_lr: {type: float, low: 1.0e-5, high: 3.0e-3, log: true}
  agent.critic_lr: {type: float, low: 1.0e-5, high: 3.0e-3, log: true}
  agent.batch_size: {type: categorical, choices: [64, 128, 256, 512, 1024]}
  agent.exploration_noise: {type: float, low: 0.02, high: 0.5}
  agent.tau: {type: float, low: 0.001, high: 0.05, log: true}
  agent.policy_noise: {type: float, low: 0.05, high: 0.5}
  agent.noise_clip: {type: float, low: 0.1, high: 1.0}
  agent.policy_delay: {type: int, low: 1, high: 4}
  agent.gamma: {type: categorical, choices: [0.98, 0.99, 0.995]}
  agent.hidden_sizes: {type: categorical, choices: ["[256,256]", "[400,300]", "[512,512]"]}
  env.fall_penalty: {type: categorical, choices: [null, -50.0, -10.0, 0.0]}
  env.reward_scale: {type: categorical, choices: [1.0, 0.5, 0.2]}
  env.action_repeat: {type: int, low: 1, high: 3}
  agent.noise_schedule: {type: categorical, choices: [constant, linear, exponential]}
  agent.exploration_noise_final: {type: float, low: 0.0, high: 0.1}
  agent.lr_schedule: {type: categorical, choices: [constant, linear, cosine]}
