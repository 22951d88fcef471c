# Population-based training: the seed paper's "dynamic adjustment of hyperparameters, such
# as learning rates and noise levels" during training, 8 members in one process.
#   tatd3 sweep sweeps/pbt.yaml
#   tatd3 sweep sweeps/pbt.yaml env.id=Pendulum-v1 train.total_steps=6000 train.eval_every=1000
study: pbt
mode: pbt

objective:
  metric: eval/mean
  aggregate: last_k_mean
  k: 3
  direction: maximize

sampler:
  name: random          # the initial values of the members
  seed: 0

pruner:
  name: none

pbt:
  population: 8
  interval: 30000       # env frames between exploit/explore rounds (a multiple of eval_every)
  quantile: 0.25        # the bottom quarter copies a member of the top quarter
  resample: 0.25        # else each value is multiplied by one of its factors
  copy_buffer: false
  seed: 0
  perturb:
    agent.actor_lr: [0.8, 1.25]
    agent.critic_lr: [0.8, 1.25]
    agent.exploration_noise: [0.8, 1.25]

# paper_normal's settings, as one population of 8 (one core).
base_overrides:
  - +experiment=paper_normal_long
  - train.eval_every=10000
  - tracking.video=false

params:
  agent.actor_lr: {type: float, low: 1.0e-4, high: 3.0e-3, log: true}
  agent.critic_lr: {type: float, low: 1.0e-4, high: 3.0e-3, log: true}
  agent.exploration_noise: {type: float, low: 0.02, high: 0.5}
