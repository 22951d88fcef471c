# @package _global_
# Best trial 57 of study 'future_work' (sqlite:///runs/study/optuna.db): value 312.8.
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
  actor_lr: 0.0014822525172354475
  critic_lr: 0.0016445579472294685
  batch_size: 512
  exploration_noise: 0.222131660002425
tags:
  best_of_study: future_work
  best_trial: '57'
