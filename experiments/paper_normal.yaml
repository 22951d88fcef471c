# @package _global_
# The seed paper's BipedalWalker-v3 experiment: TATD3 for 300 episodes.
#   tatd3 train +experiment=paper_normal train.seed=1
defaults:
  - override /env: bipedal_walker
  - override /agent: tatd3

train:
  max_episodes: 300
  total_steps: 480000       # 300 episodes x 1600 steps: the episode budget binds first
  eval_every: 10000
  eval_episodes: 10

tags:
  group: paper_normal
