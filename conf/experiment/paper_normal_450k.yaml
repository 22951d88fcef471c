# @package _global_
# The future-work study's trial 81 (batch 1024, actor lr 8.2e-5, critic lr 1.2e-3, noise
# 0.32) on paper_normal_untuned's settings: for a 450k-frame budget, where it was validated
# (experiments/results/future_work/validation.csv); not for the paper's 300 episodes
# (docs/results.md compares both).
# With the 450k budget and 20-episode evaluations the validation used:
#   tatd3 train +experiment=paper_normal_450k train.max_episodes=null train.total_steps=150000 \
#     train.eval_episodes=20 train.seed=1
defaults:
  - paper_normal_untuned

agent:                      # TD3's defaults: 1e-3, 1e-3, 256, 0.1
  actor_lr: 8.245479032019653e-05
  critic_lr: 0.0012479007251512532
  batch_size: 1024
  exploration_noise: 0.3223321453711503

tags:
  group: paper_normal_450k
