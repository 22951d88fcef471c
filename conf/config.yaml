# tatd3 default experiment: TATD3 (2 actors) on BipedalWalker-v3.
# Every key is typed by tatd3.config (a misspelt key or a bad type fails while composing).
defaults:
  - tatd3_schema
  - env: bipedal_walker
  - agent: tatd3
  - train: default
  - tracking: mlflow
  - _self_

device: auto   # auto (CUDA when present), cpu or cuda

hydra:
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${env.id}_s${train.seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    name: train
    chdir: false
