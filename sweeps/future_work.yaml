# The seed paper's future work: tune batch size first, then learning rates and exploration.
#   tatd3 sweep sweeps/future_work.yaml n_trials=30 workers=2
#   tatd3 sweep sweeps/future_work.yaml n_trials=6 workers=2 env.id=Pendulum-v1 train.total_steps=3000
study: future_work

objective:
  metric: eval/mean        # deterministic evaluation return
  aggregate: last_k_mean   # last_k_mean | best | final
  k: 3
  direction: maximize

sampler:
  name: tpe                # tpe | random | cmaes | qmc | gp
  seed: 0
  n_startup_trials: 8

pruner:
  name: median             # median | percentile | halving | hyperband | none
  n_startup_trials: 4
  n_warmup_steps: 20000

seeds_per_trial: 1

# The per-trial budget; anything given on the command line overrides these.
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
