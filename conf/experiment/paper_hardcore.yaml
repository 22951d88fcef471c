# @package _global_
# The seed paper's BipedalWalkerHardcore-v3 experiment: TATD3 for 1200 episodes, with
# paper_normal's environment settings (actions repeated 3 frames, a fall scores -10 for
# learning; logged returns are always the original ones).
#   tatd3 train +experiment=paper_hardcore train.seed=1
defaults:
  - override /env: bipedal_walker_hardcore
  - override /agent: tatd3

env:
  action_repeat: 3
  fall_penalty: -10.0

train:
  max_episodes: 1200
  total_steps: 800000       # agent steps (2.4M frames): the episode budget binds first
  learning_starts: 5000
  eval_every: 10000         # every 30k frames, 10 deterministic episodes
  eval_episodes: 10
  checkpoint_every: 10000
  threads: 1

tags:
  group: paper_hardcore
