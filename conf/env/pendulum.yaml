id: Pendulum-v1
fall_penalty: null
reward_scale: 1.0
action_repeat: 1
