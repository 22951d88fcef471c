total_steps: 1000000
max_episodes: null
learning_starts: null  # random steps first; null = 10% of total_steps, at most 10000
utd: 1                # gradient updates per env step
eval_every: null       # null = total_steps / 10, clamped to [1000, 10000]
eval_episodes: 10
seed: 0
checkpoint_every: 20000
keep_eval_policies: false  # also save each evaluated policy: checkpoints/evals/<frames>.pt
threads: 0            # torch threads; 0 = all cores
progress: true
log_every: 1000
