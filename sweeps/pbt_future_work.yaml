# Issue 15 item 3: population-based training over the future-work study's keys (actor and
# critic lr, batch size, exploration noise, the same ranges), against the study's validated
# static winner at the same total frames: its 5 seeds x 150k agent steps (2.25M frames) are
# 8 members x 93,750 agent steps (281,250 frames each) here, with the validation's protocol
# (paper_normal's env settings, fp32, 20-episode evaluations). On a CPU with bf16 matmuls
# (avx512_bf16, amx_bf16) experiments/future_work_pipeline.sh adds agent.precision=bf16:
# 2.2x the member steps/s of fp32 on a Zen 5's 2 threads (~3.1 h in all there, ~6 h in fp32),
# more than a session, whose host loses runs/. The published PBT is cut to 40,000 steps
# (120k frames per member, a study trial's budget; a rerun may extend or cut
# train.total_steps), against the static runs cut at the same total (pbt_vs_static.py's
# last row):
#   tatd3 sweep sweeps/pbt_future_work.yaml threads=2 agent.precision=bf16 train.total_steps=40000
#   python experiments/pbt_vs_static.py --pbt runs/sweeps/pbt_future_work/pbt \
#     --static runs/sweeps/future_work/validate-<id> --out experiments/results/pbt_vs_static
study: pbt_future_work
mode: pbt

objective:
  metric: eval/mean
  aggregate: last_k_mean
  k: 3
  direction: maximize

sampler:
  name: random          # the members' initial values, drawn from the study's ranges
  seed: 0

pruner:
  name: none

pbt:
  population: 8
  interval: 30000       # env frames between exploit/explore rounds: every 2 evaluations (9)
  quantile: 0.25        # the bottom quarter copies a member of the top quarter
  resample: 0.25        # else each value is multiplied by one of its factors
  copy_buffer: false
  seed: 0
  perturb:
    agent.actor_lr: [0.8, 1.25]
    agent.critic_lr: [0.8, 1.25]
    agent.exploration_noise: [0.8, 1.25]
    # agent.batch_size, a categorical, steps to a neighbouring choice or stays

base_overrides:
  - +experiment=paper_normal
  - train.max_episodes=null     # the step budget binds, as in the validation
  - train.total_steps=93750     # 281,250 frames: 8 of these = 5 validation runs of 450k
  - train.eval_every=5000
  - train.eval_episodes=20
  - agent.precision=fp32
  - tracking.video=false

params:
  agent.actor_lr: {type: float, low: 1.0e-5, high: 3.0e-3, log: true}
  agent.critic_lr: {type: float, low: 1.0e-5, high: 3.0e-3, log: true}
  agent.batch_size: {type: categorical, choices: [64, 128, 256, 512, 1024]}
  agent.exploration_noise: {type: float, low: 0.02, high: 0.5}
