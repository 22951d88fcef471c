"""Stable-Baselines3 TD3 with the rl-baselines3-zoo BipedalWalker-v3 settings, tracked like ours.

    pip install -e ".[bench]"
    python experiments/baselines/sb3_td3.py --steps 300000 --seed 0 [--env BipedalWalker-v3]

It logs into the same MLflow store (``$MLFLOW_TRACKING_URI``, default sqlite:///mlflow.db)
with the same metric names as ``tatd3 train`` (train/episode_return, train/return_mean100,
eval/mean, ...), params ``env.id``, ``agent.n_actors=sb3`` and the tag ``group=sb3_td3``, so
the notebooks and ``tatd3 report`` put it on the same plots.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import deque

import gymnasium as gym
import numpy as np
from mlflow.tracking import MlflowClient
from stable_baselines3 import TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise

from tatd3.config import EnvConfig
from tatd3.evaluation import evaluate_policy
from tatd3.tracking import get_or_create_experiment

ZOO = {
    "gamma": 0.98,
    "buffer_size": 200_000,
    "learning_starts": 10_000,
    "learning_rate": 1e-3,
    "batch_size": 256,
    "train_freq": 1,
    "gradient_steps": 1,
    "policy_kwargs": {"net_arch": [400, 300]},
}


class Tracker(BaseCallback):
    """Per-episode and per-evaluation metrics under tatd3's names, step = env step."""

    def __init__(self, client, run_id, env_id, eval_every, eval_episodes, seed):
        super().__init__()
        self.client, self.run_id = client, run_id
        self.env_cfg = EnvConfig(id=env_id)
        self.eval_every, self.eval_episodes, self.seed = eval_every, eval_episodes, seed
        self.ret, self.len, self.recent = 0.0, 0, deque(maxlen=100)
        self.t0 = time.perf_counter()

    def _on_step(self) -> bool:
        step = self.num_timesteps
        self.ret += float(self.locals["rewards"][0])
        self.len += 1
        if self.locals["dones"][0]:
            self.recent.append(self.ret)
            for key, value in (
                ("train/episode_return", self.ret),
                ("train/episode_length", self.len),
                ("train/return_mean100", float(np.mean(self.recent))),
            ):
                self.client.log_metric(self.run_id, key, value, step=step)
            self.ret, self.len = 0.0, 0
        if step % self.eval_every == 0:

            def policy(obs):
                return self.model.predict(obs, deterministic=True)[0]

            result = evaluate_policy(
                policy, self.env_cfg, self.eval_episodes, self.seed + 1_000_000
            )
            self.client.log_metric(self.run_id, "eval/mean", result["mean"], step=step)
            self.client.log_metric(self.run_id, "eval/std", result["std"], step=step)
            sps = step / (time.perf_counter() - self.t0)
            self.client.log_metric(self.run_id, "train/steps_per_s", sps, step=step)
        return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="BipedalWalker-v3")
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--experiment", default="tatd3")
    args = parser.parse_args()
    uri = os.environ.get("MLFLOW_TRACKING_URI", "sqlite:///mlflow.db")
    client = MlflowClient(tracking_uri=uri)
    exp_id = get_or_create_experiment(client, uri, args.experiment)
    run = client.create_run(
        exp_id,
        tags={"group": "sb3_td3", "env_id": args.env, "seed": str(args.seed)},
        run_name=f"sb3-td3-s{args.seed}",
    )
    run_id = run.info.run_id
    for key, value in {
        "env.id": args.env,
        "agent.n_actors": "sb3",
        "train.seed": args.seed,
        "train.total_steps": args.steps,
        **{f"sb3.{k}": v for k, v in ZOO.items()},
    }.items():
        client.log_param(run_id, key, str(value))
    env = gym.make(args.env)
    model = TD3(
        "MlpPolicy",
        env,
        action_noise=NormalActionNoise(np.zeros(4), 0.1 * np.ones(4)),
        seed=args.seed,
        verbose=0,
        **ZOO,
    )
    status = "FAILED"
    try:
        model.learn(
            args.steps,
            callback=Tracker(
                client, run_id, args.env, args.eval_every, args.eval_episodes, args.seed
            ),
        )
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        client.set_terminated(run_id, status=status)


if __name__ == "__main__":
    main()
