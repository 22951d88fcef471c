# TATD3: TD3's defaults with two actors trained through min(Q1, Q2).
n_actors: 2
actor_lr: 0.001
critic_lr: 0.001
batch_size: 256
buffer_size: 1000000
exploration_noise: 0.1
exploration_noise_final: 0.1
noise_schedule: constant     # constant | linear | exponential
noise_decay_steps: 500000
policy_noise: 0.2
noise_clip: 0.5
policy_delay: 2
tau: 0.005
gamma: 0.99
hidden_sizes: [400, 300]
actor_q: min                 # min | q1
action_selection: mean       # mean | best_q
lr_schedule: constant        # constant | linear | cosine
precision: fp32              # fp32 | bf16
