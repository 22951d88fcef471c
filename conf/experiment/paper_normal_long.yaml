# @package _global_
# paper_normal_untuned (TD3's default hyperparameters) for longer, to get a TATD3 policy that
# holds 300 over 100 test episodes: a 450k-frame budget instead of 300 episodes, the learning
# rates decayed linearly to 0 over it so that the last policies settle, and 20-episode
# evaluations so that best.pt means more. The README's solved run (normal_tatd3_long_s0).
#   tatd3 train +experiment=paper_normal_long train.seed=0
defaults:
  - paper_normal_untuned

agent:
  lr_schedule: linear

train:
  max_episodes: null
  total_steps: 150000       # agent steps = 450k frames at action_repeat 3
  eval_episodes: 20

tags:
  group: paper_normal_long
