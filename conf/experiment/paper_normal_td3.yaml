# @package _global_
# The TD3 ablation of paper_normal: the same settings with one actor and TD3's actor rule
# (so, today, paper_normal_td3_untuned's). paper_normal_450k_td3 has trial 81's values.
#   tatd3 train +experiment=paper_normal_td3 train.seed=1
defaults:
  - paper_normal
  - override /agent: td3

tags:
  group: paper_normal_td3
