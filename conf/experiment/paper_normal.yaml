# @package _global_
# The seed paper's BipedalWalker-v3 experiment, and what `make train` runs: TATD3 for 300
# episodes, actions repeated 3 frames, a fall scoring -10 instead of -100 for learning
# (logged returns are always the original ones), with TD3's default hyperparameters (actor
# and critic lr 1e-3, batch 256, exploration noise 0.1): paper_normal_untuned's settings.
# A config becomes this default only where its paired 95% interval against
# paper_normal_untuned is above 0 (what has been compared: docs/results.md).
#   tatd3 train +experiment=paper_normal train.seed=1
defaults:
  - paper_normal_untuned

tags:
  group: paper_normal
