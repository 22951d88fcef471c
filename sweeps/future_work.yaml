# The seed paper's future work: which learning rates, batch size and exploration noise make
# TATD3 learn fastest (batch size first, the paper guessed). The published study:
#   tatd3 sweep sweeps/future_work.yaml population=8 n_trials=48
# 48 trials of 40k agent steps (120k frames) with paper_normal's env settings, 8 trials per
# process in lockstep, successive halving at 10k and 30k steps, TPE.
# A quick try of the machinery:
#   tatd3 sweep sweeps/future_work.yaml population=4 n_trials=8 study=try env.id=Pendulum-v1 \
#     train.total_steps=3000 train.eval_every=500 train.learning_starts=500 env.action_repeat=1
study: future_work

objective:
  metric: eval/mean        # deterministic evaluation return
  aggregate: last_k_mean   # last_k_mean | best | final
  k: 3                     # the evaluations at 30k, 35k and 40k steps
  direction: maximize

sampler:
  name: tpe                # tpe | random | cmaes | qmc | gp
  seed: 0
  n_startup_trials: 8      # the first population is random; TPE runs with constant_liar

pruner:
  name: halving            # compares trials at the same rung, finished or not: fits lockstep
  min_resource: 10000      # agent steps (30k frames): rungs at 10k and 30k
  reduction_factor: 3      # a third of the trials go on at each rung

seeds_per_trial: 1

# The per-trial budget and protocol; anything given on the command line overrides these.
base_overrides:
  - +experiment=paper_normal       # action repeat 3, fall -10, 5k random steps
  - train.max_episodes=null        # the step budget binds, not paper_normal's 300 episodes
  - train.total_steps=40000        # 120k frames
  - train.eval_every=5000          # 15k frames
  - train.eval_episodes=5
  - train.checkpoint_every=2500    # a killed worker's trials are re-queued and go on from here
  # bf16 where the CPU has bf16 instructions (Zen 4/5, AMX), fp32 where it would be emulated
  # (Zen 2/3: about 12x slower). The published study ran in bf16 on a Zen 4 (its stored
  # spec and every trial's overrides say agent.precision=bf16); append agent.precision=bf16
  # to rerun it as it ran.
  - agent.precision=auto
  - tracking.video=false

params:
  agent.actor_lr: {type: float, low: 1.0e-5, high: 3.0e-3, log: true}
  agent.critic_lr: {type: float, low: 1.0e-5, high: 3.0e-3, log: true}
  agent.batch_size: {type: categorical, choices: [64, 128, 256, 512, 1024]}
  agent.exploration_noise: {type: float, low: 0.02, high: 0.5}
