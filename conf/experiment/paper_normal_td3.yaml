# @package _global_
# The TD3 ablation of paper_normal: the same tuned settings (trial 81's lrs, batch size and
# noise) with one actor and TD3's actor rule. paper_normal_td3_untuned has TD3's defaults.
#   tatd3 train +experiment=paper_normal_td3 train.seed=1
defaults:
  - paper_normal
  - override /agent: td3

tags:
  group: paper_normal_td3
