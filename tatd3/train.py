"""The training loop: ``train(config, run_dir, report=...) -> metrics``.

``tatd3 train`` and every sweep trial call this same function. It collects experience,
updates the agent, evaluates every ``train.eval_every`` steps (calling ``report(step,
mean)`` so a sweep can prune), checkpoints at episode boundaries and writes
``summary.json``.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from tatd3.agent import TATD3Agent, resolve_device
from tatd3.buffer import ReplayBuffer
from tatd3.checkpoint import atomic_write_text, save_checkpoint, write_json
from tatd3.config import Config, from_dict, to_dict
from tatd3.envs import make_env
from tatd3.errors import UserError
from tatd3.evaluation import evaluate_policy
from tatd3.logger import NullLogger, RunLogger
from tatd3.masking import mask_uri
from tatd3.run import (
    MEAN_WINDOW,
    RunPaths,
    build_summary,
    episodes_to_threshold,  # noqa: F401 - part of this module's API since the start
    load_state,
    policy_state,
    solved_at,  # noqa: F401
)
from tatd3.schedules import exploration_noise, lr_factor

EVAL_SEED_OFFSET = 1_000_000

Report = Callable[[int, float], None]


class StopTraining(Exception):  # noqa: N818 - a control-flow signal, not an error
    """Raised by a ``report`` callback to stop a run early (e.g. a pruned trial)."""

    status = "KILLED"


class NonFiniteError(RuntimeError):
    """A loss or return became NaN or infinite."""


def latest_checkpoint(run_dir: Path) -> Path:
    """The resumable checkpoint of a run directory, or a one-line error."""
    path = RunPaths(run_dir).latest
    if not path.is_file():
        raise UserError(f"resume={str(run_dir)!r} holds no checkpoint (looked for {path})")
    return path


def resume_config(run_dir: Path) -> Config:
    """The config a run directory was started with (from its latest checkpoint)."""
    return from_dict(load_state(latest_checkpoint(run_dir))["config"])


class Trainer:
    """State of one run; :meth:`run` is the loop."""

    def __init__(self, config: Config, run_dir: Path, report: Report | None, logger: RunLogger):
        self.config = config
        self.run_dir = Path(run_dir)
        self.paths = RunPaths(run_dir)
        self.report = report
        self.logger = logger
        t, a = config.train, config.agent
        torch.set_num_threads(t.threads or os.cpu_count() or 1)
        self.device = resolve_device(config.device)
        self.env = make_env(config.env)
        obs_dim = self.env.observation_space.shape[0]
        act_dim = self.env.action_space.shape[0]
        self.agent = TATD3Agent(obs_dim, act_dim, a, self.device, t.seed)
        self.buffer = ReplayBuffer(min(a.buffer_size, t.total_steps), obs_dim, act_dim, t.seed + 1)
        self.rng = np.random.default_rng(t.seed + 2)  # behaviour noise and random actions
        self.step = 0  # agent steps (what train.total_steps counts)
        self.env_steps = 0  # environment frames: step x env.action_repeat, less at episode ends
        self.episode_returns: list[float] = []
        self.episode_lengths: list[int] = []
        self.episode_end_steps: list[int] = []
        self.episode_end_env_steps: list[int] = []
        self.episode_end_wall: list[float] = []
        self.evals: list[dict] = []
        self.best_eval = -math.inf
        self.wall_before = 0.0
        self.next_checkpoint = t.checkpoint_every
        self.env_rng_state: dict | None = None

    # ------------------------------------------------------------ checkpoints
    def _state(self) -> dict:
        return {
            "kind": "full",
            "config": saved_config(self.config),
            "obs_dim": self.agent.obs_dim,
            "act_dim": self.agent.act_dim,
            "agent": self.agent.state_dict(),
            "buffer": self.buffer.state_dict(),
            "rng": self.rng.bit_generator.state,
            "env_rng": self.env.unwrapped.np_random.bit_generator.state,
            "step": self.step,
            "env_steps": self.env_steps,
            "episode_returns": list(self.episode_returns),
            "episode_lengths": list(self.episode_lengths),
            "episode_end_steps": list(self.episode_end_steps),
            "episode_end_env_steps": list(self.episode_end_env_steps),
            "episode_end_wall": list(self.episode_end_wall),
            "evals": list(self.evals),
            "best_eval": self.best_eval,
            "wall_s": self._wall(),
            "next_checkpoint": self.next_checkpoint,
            "mlflow_run_id": self.logger.run_id,
        }

    def _policy_state(self) -> dict:
        best_q = self.config.agent.action_selection == "best_q"
        return policy_state(
            saved_config(self.config),
            self.agent.obs_dim,
            self.agent.act_dim,
            self.agent.actor.state_dict(),
            self.agent.critic.state_dict() if best_q else None,
            self.step,
        )

    def load(self, path: Path) -> None:
        """Continue from a full checkpoint written by :meth:`_state`."""
        state = load_state(path)
        self.agent.load_state_dict(state["agent"])
        self.buffer.load_state_dict(state["buffer"])
        self.rng.bit_generator.state = state["rng"]
        self.env_rng_state = state["env_rng"]
        self.step = int(state["step"])
        self.episode_returns = [float(r) for r in state["episode_returns"]]
        self.episode_lengths = [int(n) for n in state["episode_lengths"]]
        self.episode_end_steps = [int(n) for n in state["episode_end_steps"]]
        self.env_steps = int(state["env_steps"])
        self.episode_end_env_steps = [int(n) for n in state["episode_end_env_steps"]]
        self.episode_end_wall = [float(w) for w in state["episode_end_wall"]]
        self.evals = list(state["evals"])
        self.best_eval = float(state["best_eval"])
        self.wall_before = float(state["wall_s"])
        self.next_checkpoint = int(state["next_checkpoint"])

    # ------------------------------------------------------------ pieces
    def _wall(self) -> float:
        """Wall seconds of this run so far, across resumes."""
        return self.wall_before + (time.perf_counter() - self.t_start)

    def _reset_env(self) -> np.ndarray:
        if self.step == 0 and self.env_rng_state is None:
            obs, _ = self.env.reset(seed=self.config.train.seed)
            return obs
        if self.env_rng_state is not None:  # first reset after a resume
            self.env.reset(seed=self.config.train.seed)
            self.env.unwrapped.np_random.bit_generator.state = self.env_rng_state
            self.env_rng_state = None
        obs, _ = self.env.reset()
        return obs

    def _act(self, obs: np.ndarray) -> np.ndarray:
        t, a = self.config.train, self.config.agent
        if self.step < t.learning_starts:
            return self.rng.uniform(-1.0, 1.0, self.agent.act_dim).astype(np.float32)
        sigma = exploration_noise(
            a.noise_schedule,
            a.exploration_noise,
            a.exploration_noise_final,
            a.noise_decay_steps,
            self.step,
        )
        return self.agent.explore(obs, sigma, self.rng)

    def _learn(self) -> None:
        t, a = self.config.train, self.config.agent
        if a.lr_schedule != "constant":
            self.agent.set_lr_factor(lr_factor(a.lr_schedule, self.step, t.total_steps))
        for _ in range(t.utd):
            self.agent.update(self.buffer.sample(a.batch_size, self.device))

    def _evaluate(self) -> dict:
        t = self.config.train
        result = evaluate_policy(
            self.agent.policy, self.config.env, t.eval_episodes, t.seed + EVAL_SEED_OFFSET
        )
        if not math.isfinite(result["mean"]):
            raise NonFiniteError(f"evaluation return is {result['mean']} at step {self.step}")
        self.evals.append(
            {
                "step": self.step,
                "env_step": self.env_steps,
                "mean": result["mean"],
                "std": result["std"],
            }
        )
        self.logger.log_metrics(
            {"eval/mean": result["mean"], "eval/std": result["std"]}, self.env_steps
        )
        if t.keep_eval_policies:
            # Named by env frames, so a resumed run that replays this evaluation rewrites
            # the same file with the same weights.
            save_checkpoint(
                self.paths.eval_policy(self.env_steps),
                {**self._policy_state(), "env_step": self.env_steps, "eval_mean": result["mean"]},
            )
        if result["mean"] > self.best_eval:
            self.best_eval = result["mean"]
            save_checkpoint(self.paths.best, self._policy_state())
        if self.report is not None:
            self.report(self.step, result["mean"])
        return result

    def _log_training(self, sps: float) -> None:
        agent = self.agent
        losses = {
            "train/critic_loss": agent.last_critic_loss.item(),
            "train/actor_loss": agent.last_actor_loss.item(),
            "train/q_mean": agent.last_q_mean.item(),
        }
        for name, value in losses.items():
            if not math.isfinite(value):
                raise NonFiniteError(f"{name} became {value} at step {self.step}")
        if self.step <= self.config.train.learning_starts:
            losses = {}
        self.logger.log_metrics({**losses, "train/steps_per_s": sps}, self.env_steps)

    def _end_episode(self, ep_return: float, ep_len: int) -> None:
        self.episode_returns.append(ep_return)
        self.episode_lengths.append(ep_len)
        self.episode_end_steps.append(self.step)
        self.episode_end_env_steps.append(self.env_steps)
        self.episode_end_wall.append(self._wall())
        mean100 = float(np.mean(self.episode_returns[-MEAN_WINDOW:]))
        self.logger.log_metrics(
            {
                "train/episode_return": ep_return,
                "train/episode_length": ep_len,
                "train/return_mean100": mean100,
            },
            self.env_steps,
        )
        every = self.config.train.checkpoint_every
        if self.step >= self.next_checkpoint:
            self.next_checkpoint = (self.step // every + 1) * every
            save_checkpoint(self.paths.latest, self._state())

    def _done(self) -> bool:
        t = self.config.train
        if self.step >= t.total_steps:
            return True
        return t.max_episodes is not None and len(self.episode_returns) >= t.max_episodes

    # ------------------------------------------------------------ loop
    def run(self) -> dict:
        """Train until ``train.total_steps`` or ``train.max_episodes``; return the summary."""
        t = self.config.train
        self.t_start = time.perf_counter()
        bar = tqdm(
            total=t.total_steps,
            initial=self.step,
            disable=not t.progress,
            desc="train",
            unit="step",
            mininterval=1.0,
            dynamic_ncols=True,
        )
        recent = deque(self.episode_returns[-MEAN_WINDOW:], maxlen=MEAN_WINDOW)
        window_t, window_step = time.perf_counter(), self.step
        sps = 0.0
        obs = self._reset_env()
        ep_return, ep_len = 0.0, 0
        try:
            while not self._done():
                action = self._act(obs)
                next_obs, reward, terminated, truncated, info = self.env.step(action)
                self.buffer.add(obs, action, reward, next_obs, terminated)
                ep_return += info["raw_reward"]
                ep_len += 1
                self.step += 1
                self.env_steps += info["frames"]
                if self.step >= t.learning_starts:
                    self._learn()
                if self.step % t.log_every == 0:
                    now = time.perf_counter()
                    sps = (self.step - window_step) / max(now - window_t, 1e-9)
                    window_t, window_step = now, self.step
                    self._log_training(sps)
                if self.step % t.eval_every == 0:
                    self._evaluate()
                if terminated or truncated:
                    self._end_episode(ep_return, ep_len)
                    recent.append(ep_return)
                    bar.set_postfix(
                        ep=len(self.episode_returns),
                        ret=f"{ep_return:.1f}",
                        mean100=f"{np.mean(recent):.1f}",
                        sps=f"{sps:.0f}",
                        refresh=False,
                    )
                    ep_return, ep_len = 0.0, 0
                    obs = self._reset_env() if not self._done() else next_obs
                else:
                    obs = next_obs
                if self.step % 100 == 0:
                    bar.update(self.step - bar.n)
            bar.update(self.step - bar.n)
            return self._finish()
        finally:
            bar.close()
            self.env.close()

    def _finish(self) -> dict:
        if not self.evals or self.evals[-1]["step"] != self.step:
            self._evaluate()
        wall = self._wall()
        save_checkpoint(self.paths.final, self._state())
        summary = build_summary(
            env_id=self.config.env.id,
            n_actors=self.config.agent.n_actors,
            seed=self.config.train.seed,
            total_steps=self.step,
            env_steps=self.env_steps,
            episode_returns=self.episode_returns,
            episode_end_env_steps=self.episode_end_env_steps,
            episode_end_wall=self.episode_end_wall,
            evals=self.evals,
            wall_s=wall,
            mlflow_run_id=self.logger.run_id,
        )
        write_json(self.paths.summary, summary)
        self._write_outputs()
        return summary

    def _write_outputs(self) -> None:
        """The learning-curve figure and (with ``tracking.video``) one episode as a GIF."""
        from tatd3.plots import learning_curve_png

        cfg = self.config
        learning_curve_png(
            self.episode_returns,
            self.episode_end_env_steps,
            self.evals,
            self.paths.curve,
            title=f"{cfg.env.id}  n_actors={cfg.agent.n_actors}  seed={cfg.train.seed}",
        )
        if cfg.tracking.video:
            from tatd3.evaluation import record_video

            record_video(self.agent.policy, cfg.env, self.paths.video, seed=0)


def saved_config(config: Config) -> dict:
    """The config as stored in files: a password in ``tracking.uri`` is masked."""
    data = to_dict(config)
    data["tracking"]["uri"] = mask_uri(data["tracking"]["uri"])
    return data


def write_resolved_config(config: Config, path: Path) -> None:
    """The run's resolved config as YAML (``config.yaml`` in the run directory)."""
    import yaml

    atomic_write_text(path, yaml.safe_dump(saved_config(config), sort_keys=False))


def train(
    config: Config,
    run_dir: Path,
    report: Report | None = None,
    logger: RunLogger | None = None,
    resume: bool = False,
) -> dict:
    """Run one training run in ``run_dir`` and return its ``summary.json`` contents.

    ``report(step, eval_mean)`` is called after every evaluation; it may raise
    :class:`StopTraining` to end the run early. With ``resume=True`` the run continues
    from ``run_dir/checkpoints/latest.pt`` and ends exactly where an uninterrupted run
    would have.
    """
    logger = logger or NullLogger()
    try:
        trainer = Trainer(config, run_dir, report, logger)
        if resume:
            trainer.load(latest_checkpoint(run_dir))
        else:
            write_resolved_config(config, RunPaths(run_dir).config)
        summary = trainer.run()
        logger.log_run_outputs(Path(run_dir))
    except StopTraining as stop:
        logger.finish(stop.status, error=str(stop) or None)
        raise
    except KeyboardInterrupt:
        logger.finish("KILLED", error="interrupted")
        raise
    except BaseException as exc:
        logger.finish("FAILED", error=f"{type(exc).__name__}: {exc}")
        raise
    logger.finish("FINISHED")
    return summary
