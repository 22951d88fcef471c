# Plain TD3 (Fujimoto et al. 2018): one actor trained through Q1.
defaults:
  - tatd3
  - _self_
n_actors: 1
actor_q: q1
