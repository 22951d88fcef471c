"""Stable-Baselines3 TD3 with the rl-baselines3-zoo BipedalWalker-v3 settings, tracked like ours.

    pip install -e ".[bench]"
    python experiments/baselines/sb3_td3.py --steps 200000 --seed 0 --out runs/sb3_td3_s0
    # on our env settings: actions repeated 3 frames, a fall scoring -10 (same wrapper)
    python experiments/baselines/sb3_td3.py --env-settings same --steps 300000 --seed 0

``--steps`` counts environment frames in both cases, so raw and "same" runs share an x axis;
with ``--env-settings same`` SB3 makes one update per agent step, that is per 3 frames, as
our runs do. Logged and evaluated returns are always the environment's original ones.

It writes ``--out``: ``summary.json`` with the keys of ours (``n_actors`` is "sb3"),
``eval.json`` (the final policy over ``--final-eval-episodes`` deterministic episodes,
scored by the same ``tatd3.evaluation.evaluate_policy``) and ``model.zip``.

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
from pathlib import Path

import numpy as np
import torch
from mlflow.tracking import MlflowClient
from stable_baselines3 import TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise

from tatd3.checkpoint import write_json
from tatd3.config import DEFAULT_TRACKING_URI, EnvConfig
from tatd3.envs import make_env
from tatd3.evaluation import evaluate_policy
from tatd3.member import EVAL_SEED_OFFSET
from tatd3.process import interrupt_on_signals, machine_name, running_clock
from tatd3.run import RunPaths, build_summary
from tatd3.tracking_store import get_or_create_experiment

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
# paper_normal's environment settings (conf/experiment/paper_normal.yaml).
ENV_SETTINGS = {"raw": {}, "same": {"action_repeat": 3, "fall_penalty": -10.0}}


class Tracker(BaseCallback):
    """Per-episode and per-evaluation metrics under tatd3's names, step = env step."""

    def __init__(self, client, run_id, env_cfg, eval_every, eval_episodes, seed, frames):
        super().__init__()
        self.client, self.run_id = client, run_id
        self.env_cfg = env_cfg
        self.frames, self.budget = 0, frames
        self.next_eval = eval_every
        self.eval_every, self.eval_episodes, self.seed = eval_every, eval_episodes, seed
        self.ret, self.len, self.recent = 0.0, 0, deque(maxlen=100)
        self.returns: list[float] = []
        self.end_steps: list[int] = []
        self.end_wall: list[float] = []
        self.evals: list[dict] = []
        self.t0 = running_clock()
        self.cpu0 = time.process_time()

    def policy(self, obs):
        return self.model.predict(obs, deterministic=True)[0]

    def evaluate(self, step: int) -> None:
        result = evaluate_policy(
            self.policy, self.env_cfg, self.eval_episodes, self.seed + EVAL_SEED_OFFSET
        )
        self.evals.append(
            {"step": step, "env_step": step, **{k: result[k] for k in ("mean", "std")}}
        )
        self.client.log_metric(self.run_id, "eval/mean", result["mean"], step=step)
        self.client.log_metric(self.run_id, "eval/std", result["std"], step=step)
        sps = step / (running_clock() - self.t0)
        self.client.log_metric(self.run_id, "train/steps_per_s", sps, step=step)

    def _on_step(self) -> bool:
        # Steps are env frames; the reward is the original one (our wrapper's raw_reward).
        info = self.locals["infos"][0]
        self.frames += int(info.get("frames", 1))
        step = self.frames
        self.ret += float(info.get("raw_reward", self.locals["rewards"][0]))
        self.len += 1
        if self.locals["dones"][0]:
            self.recent.append(self.ret)
            self.returns.append(self.ret)
            self.end_steps.append(step)
            self.end_wall.append(running_clock() - self.t0)
            for key, value in (
                ("train/episode_return", self.ret),
                ("train/episode_length", self.len),
                ("train/return_mean100", float(np.mean(self.recent))),
            ):
                self.client.log_metric(self.run_id, key, value, step=step)
            self.ret, self.len = 0.0, 0
        if step >= self.next_eval:
            self.next_eval += self.eval_every
            self.evaluate(step)
        return step < self.budget


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="BipedalWalker-v3")
    parser.add_argument("--steps", type=int, default=200_000, help="budget in env frames")
    parser.add_argument("--env-settings", choices=sorted(ENV_SETTINGS), default="raw")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--final-eval-episodes", type=int, default=100)
    parser.add_argument("--final-eval-seed", type=int, default=0, help="as tatd3 evaluate's seed=")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 per core used)")
    parser.add_argument("--experiment", default="tatd3")
    parser.add_argument(
        "--out", type=Path, default=None, help="run dir (default runs/sb3_td3_s<seed>)"
    )
    args = parser.parse_args()
    # SIGINT (even when a shell's background job inherited it ignored) and SIGTERM close the
    # MLflow run as KILLED instead of leaving it RUNNING.
    interrupt_on_signals()
    torch.set_num_threads(args.threads)
    env_cfg = EnvConfig(id=args.env, **ENV_SETTINGS[args.env_settings])
    out = args.out or Path("runs") / f"sb3_td3_{args.env_settings}_s{args.seed}"
    out.mkdir(parents=True, exist_ok=True)
    uri = os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI  # as tatd3 train's
    client = MlflowClient(tracking_uri=uri)
    exp_id = get_or_create_experiment(client, uri, args.experiment)
    run = client.create_run(
        exp_id,
        tags={
            "group": f"sb3_td3_{args.env_settings}",
            "env_id": args.env,
            "seed": str(args.seed),
            "run_dir": str(out),
            "env_settings": args.env_settings,
            "machines": machine_name(),
        },
        run_name=f"sb3-td3-{args.env_settings}-{args.env}-s{args.seed}",
    )
    run_id = run.info.run_id
    for key, value in {
        "env.id": args.env,
        "agent.n_actors": "sb3",
        "train.seed": args.seed,
        "train.total_steps": args.steps,
        "env.action_repeat": env_cfg.action_repeat,
        "env.fall_penalty": env_cfg.fall_penalty,
        "train.eval_every": args.eval_every,
        "train.eval_episodes": args.eval_episodes,
        **{f"sb3.{k}": v for k, v in ZOO.items()},
    }.items():
        client.log_param(run_id, key, str(value))
    # The same wrapper as ours (with "raw" it only rescales actions, a no-op here).
    env = make_env(env_cfg)
    model = TD3(
        "MlpPolicy",
        env,
        action_noise=NormalActionNoise(
            np.zeros(env.action_space.shape), 0.1 * np.ones(env.action_space.shape)
        ),
        seed=args.seed,
        verbose=0,
        device="cpu",
        **ZOO,
    )
    tracker = Tracker(
        client, run_id, env_cfg, args.eval_every, args.eval_episodes, args.seed, args.steps
    )
    status = "FAILED"
    try:
        # learn() counts agent steps; the callback stops it at the frame budget.
        model.learn(args.steps, callback=tracker)
        wall = running_clock() - tracker.t0
        cpu = time.process_time() - tracker.cpu0
        frames = tracker.frames
        if not tracker.evals or tracker.evals[-1]["step"] != frames:
            tracker.evaluate(frames)
        model.save(out / "model.zip")
        final = evaluate_policy(
            tracker.policy, tracker.env_cfg, args.final_eval_episodes, args.final_eval_seed
        )
        final = {
            "env_id": args.env,
            "checkpoint": str(out / "model.zip"),
            "seed": args.final_eval_seed,
            **final,
        }
        write_json(out / "eval.json", final)
        summary = build_summary(
            env_id=args.env,
            n_actors="sb3",
            seed=args.seed,
            total_steps=model.num_timesteps,
            env_steps=frames,
            episode_returns=tracker.returns,
            episode_end_env_steps=tracker.end_steps,
            episode_end_wall=tracker.end_wall,
            evals=tracker.evals,
            wall_s=wall,
            cpu_s=cpu,
            machines=[machine_name()],
            mlflow_run_id=run_id,
        )
        # The eval protocol, so that a table can check that runs it compares share one.
        summary.update(eval_every=args.eval_every, eval_episodes=args.eval_episodes)
        write_json(RunPaths(out).summary, summary)
        client.log_metric(run_id, "final_eval/mean", final["mean"], step=frames)
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        client.set_terminated(run_id, status=status)


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt as exc:
        raise SystemExit(f"sb3_td3: stopped ({exc}); its MLflow run is KILLED") from None
