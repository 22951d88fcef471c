# @package _global_
# The seed paper's BipedalWalker-v3 experiment with TD3's default hyperparameters (actor and
# critic lr 1e-3, batch 256, exploration noise 0.1): what paper_normal was before the
# future-work study tuned it, and what the README's untuned rows ran. TATD3 for 300
# episodes, actions repeated 3 frames, a fall scoring -10 instead of -100 for learning
# (logged returns are always the original ones).
#   tatd3 train +experiment=paper_normal_untuned train.seed=1
defaults:
  - override /env: bipedal_walker
  - override /agent: tatd3

env:
  action_repeat: 3          # 3 frames per action: a third of the updates per frame
  fall_penalty: -10.0       # -100 on a fall swamps the critic early on

train:
  max_episodes: 300
  total_steps: 150000       # agent steps (450k frames): the episode budget binds first
  learning_starts: 5000     # 15k frames of random actions
  eval_every: 5000          # every 15k frames, 10 deterministic episodes
  eval_episodes: 10
  threads: 1                # one core per run: two runs side by side on 2 cores

tags:
  group: paper_normal_untuned
