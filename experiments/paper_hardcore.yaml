# @package _global_
# The seed paper's BipedalWalkerHardcore-v3 experiment: TATD3 for 1200 episodes.
#   tatd3 train +experiment=paper_hardcore train.seed=1
defaults:
  - override /env: bipedal_walker_hardcore
  - override /agent: tatd3

train:
  max_episodes: 1200
  total_steps: 2400000      # 1200 episodes x 2000 steps: the episode budget binds first
  eval_every: 20000
  eval_episodes: 10

tags:
  group: paper_hardcore
