# @package _global_
# The TD3 ablation of paper_normal_long: the same settings with one actor and TD3's actor rule.
#   tatd3 train +experiment=paper_normal_td3_long train.seed=0
defaults:
  - paper_normal_long
  - override /agent: td3

tags:
  group: paper_normal_td3_long
