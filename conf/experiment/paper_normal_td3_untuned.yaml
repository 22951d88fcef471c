# @package _global_
# The TD3 ablation of paper_normal_untuned (TD3's default hyperparameters): the same settings
# with one actor and TD3's actor rule. The README's untuned TD3 rows.
#   tatd3 train +experiment=paper_normal_td3_untuned train.seed=1
defaults:
  - paper_normal_untuned
  - override /agent: td3

tags:
  group: paper_normal_td3_untuned
