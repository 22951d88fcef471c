# @package _global_
# Best trial 50 of study 'future_work' (sqlite:///runs/study/optuna.db): value 264.4.
# Reproduce: tatd3 train +experiment=best/future_work
defaults:
- /experiment/paper_normal
- _self_
train:
  max_episodes: null
  total_steps: 40000
  eval_every: 5000
  eval_episodes: 5
agent:
  precision: bf16
  actor_lr: 0.00013487755457302524
  critic_lr: 0.0002559056158856219
  batch_size: 1024
  exploration_noise: 0.34727374356967206
tags:
  best_of_study: future_work
  best_trial: '50'
