# @package _global_
# The seed paper's BipedalWalker-v3 experiment, tuned: paper_normal_untuned's settings (TATD3
# for 300 episodes, actions repeated 3 frames, a fall scoring -10 instead of -100 for
# learning; logged returns are always the original ones) with the future-work study's
# validated winner, trial 81: rank 1 of the top 3 on 5 fresh seeds each to 450k frames
# (experiments/results/future_work/validation.csv; mean 312.5, 95% interval 305.7-318.2,
# against trial 57's 311.8, 304.9-318.0: a tie within the intervals). `make train` runs it.
#   tatd3 train +experiment=paper_normal train.seed=1
defaults:
  - paper_normal_untuned

agent:                      # TD3's defaults: 1e-3, 1e-3, 256, 0.1
  actor_lr: 8.245479032019653e-05
  critic_lr: 0.0012479007251512532
  batch_size: 1024
  exploration_noise: 0.3223321453711503

tags:
  group: paper_normal
