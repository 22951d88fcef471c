# Pendulum-v1: a fast smoke test (200-step episodes).
id: Pendulum-v1
