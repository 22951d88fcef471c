# @package _global_
# The TD3 ablation of paper_normal_450k: trial 81's lrs, batch size and noise with one actor
# and TD3's actor rule (the README's "TD3 ablation, tuned" rows).
#   tatd3 train +experiment=paper_normal_450k_td3 train.seed=1
defaults:
  - paper_normal_450k
  - override /agent: td3

tags:
  group: paper_normal_450k_td3
