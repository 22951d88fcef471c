id: BipedalWalkerHardcore-v3
fall_penalty: null     # null keeps BipedalWalker's -100 on a fall
reward_scale: 1.0
action_repeat: 1
