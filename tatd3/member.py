"""One run of a population (or the solo run): its env, replay buffer, RNG streams,
counters, run directory, tracker and checkpoint format.

A Box2D world cannot be saved, so a checkpoint holds the env RNG state before the
episode in progress and the actions since, and :meth:`Member.replay_episode` rebuilds it.
Everything a member owns but the agent's weights is here; the stacked agent that all
members learn through is the trainer's (:mod:`tatd3.trainer`).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from tatd3 import notices
from tatd3.agent import TATD3Agent
from tatd3.buffer import ReplayBuffer
from tatd3.checkpoint import atomic_write_text, save_checkpoint, write_json
from tatd3.config import Config, scheduled_agent, to_dict
from tatd3.envs import make_env
from tatd3.errors import NonFiniteError, UserError
from tatd3.evaluation import evaluate_policy
from tatd3.logger import RunLogger
from tatd3.noise import PINK, colored_noise
from tatd3.process import machine_name, running_clock
from tatd3.progress import Progress
from tatd3.run import MEAN_WINDOW, RunPaths, build_summary, policy_state
from tatd3.schedules import exploration_noise

# Evaluation episodes are seeded seed + EVAL_SEED_OFFSET + k, far from the training seeds.
EVAL_SEED_OFFSET = 1_000_000


# Called after every evaluation; may raise StopTraining to end the run (a pruned trial).
Report = Callable[[Progress], None]


def latest_checkpoint(run_dir: Path) -> Path:
    """The resumable checkpoint of a run directory: its final state once it has finished (a
    resume then extends its budget from there), else its ``latest.pt``; or a one-line error."""
    paths = RunPaths(run_dir)
    if paths.summary.is_file() and paths.final.is_file():
        return paths.final
    path = paths.latest
    if not path.is_file():
        raise UserError(f"resume={str(run_dir)!r} holds no checkpoint (looked for {path})")
    return path


class MemberState(enum.Enum):
    """Where a member stands (its value is what ``population.json`` records)."""

    RUNNING = "running"  # trains on
    FINISHED = "finished"  # its budget reached: final.pt and its summary
    STOPPED = "stopped"  # ended early: a pruned trial, or stopped before a resume
    FAILED = "failed"  # its losses or evaluation became NaN, or its trial failed
    DIVERGED = "diverged"  # PBT: NaN; it waits, its checkpoint kept, for a round to revive it


class Member:
    """One run of a population (or the solo run): everything it owns but the agent."""

    def __init__(
        self, index: int, config: Config, run_dir: Path, report: Report | None, logger: RunLogger
    ) -> None:
        # One piece: every attribute of a member's state, each with what it holds, in one
        # place (full_state() and load() save and restore them).
        self.index = index
        # Its member index in the stacked agent: the slot while every member trains; a
        # finished member leaves the stack (None) and those after it move up.
        self.row: int | None = index
        self.config = config
        self.run_dir = Path(run_dir)
        self.paths = RunPaths(run_dir)
        self.report = report
        self.logger = logger
        t, a = config.train, config.agent
        self.env = make_env(config.env)
        self.obs_dim = self.env.observation_space.shape[0]
        self.act_dim = self.env.action_space.shape[0]
        self.buffer = ReplayBuffer(
            min(a.buffer_size, t.total_steps), self.obs_dim, self.act_dim, t.seed + 1
        )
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
        # Process CPU seconds (all threads: core-seconds), across resumes; None where a
        # checkpoint from before they were kept was resumed (then unknown).
        self.cpu_before: float | None = 0.0
        # The machines its processes ran on, in order, each once in a row (None: a part from
        # before they were kept); a run's speed is a figure of its machine.
        self.machines: list[str | None] = []
        self.next_checkpoint = t.checkpoint_every
        # The env RNG state just before the current episode's reset (None: the seeded first
        # reset) and the actions since: a Box2D world cannot be saved, but it can be replayed.
        self.episode_rng: dict | None = None
        self.episode_actions: list[np.ndarray] = []
        self.noise_sequence: np.ndarray | None = None  # a pink member's, for this episode
        self.obs: np.ndarray | None = None
        self.ep_return, self.ep_len = 0.0, 0
        self.recent: deque = deque(maxlen=MEAN_WINDOW)
        self.state = MemberState.RUNNING
        self.reason: str | None = None  # why it stopped, failed or diverged
        self.terminal = False  # the last step ended an episode
        self.summary: dict | None = None
        self.schedule_steps = {e["step"] for e in t.schedule}
        self.apply_schedule(None)  # a step-0 entry holds from the start

    @property
    def done(self) -> bool:
        """It takes no more steps here (finished, stopped, failed, or diverged and waiting)."""
        return self.state is not MemberState.RUNNING

    def end(self, state: MemberState, reason: str | None = None) -> None:
        """It stops training: ``state`` (not RUNNING), and why."""
        assert state is not MemberState.RUNNING
        self.state, self.reason = state, reason

    def revive(self) -> None:
        """A diverged member trains on (PBT copied a good member over it)."""
        assert self.state is MemberState.DIVERGED
        self.state, self.reason = MemberState.RUNNING, None

    def apply_schedule(self, agent: TATD3Agent | None) -> bool:
        """Give this member the agent values ``train.schedule`` sets up to its current step
        (and the agent too, once it exists); True when they changed."""
        schedule = self.config.train.schedule
        new = scheduled_agent(self.config.agent, schedule, self.step) if schedule else None
        if new is None or new == self.config.agent:
            return False
        self.config = dataclasses.replace(self.config, agent=new)
        if agent is not None:
            agent.set_member_config(self.row, new)
        return True

    # ------------------------------------------------------------ env
    def start_clocks(self) -> None:
        """This process's part of the run starts now (its wall and CPU seconds), on this
        machine (added to ``machines`` where the last part ran elsewhere)."""
        self.t_start = running_clock()
        self.cpu_start = time.process_time()
        if self.done:  # a finished member trains no more here
            return
        here = machine_name()
        if not self.machines or self.machines[-1] != here:
            self.machines.append(here)
        self.logger.set_tags({"machines": "; ".join(m or "not recorded" for m in self.machines)})

    def wall(self) -> float:
        """Wall seconds of this run so far, across resumes, without the spans its process was
        stopped in (SIGSTOP: :data:`tatd3.process.running_clock`)."""
        return self.wall_before + (running_clock() - self.t_start)

    def cpu(self) -> float | None:
        """CPU seconds of the processes that trained this run (every thread's, so core-seconds;
        a population's members share their process's), across resumes; None if unknown."""
        if self.cpu_before is None:
            return None
        return self.cpu_before + (time.process_time() - self.cpu_start)

    def reset_env(self) -> None:
        """Start the next episode (the first one is seeded with ``train.seed``)."""
        if self.step == 0 and not self.episode_returns:
            self.episode_rng = None
            self.obs, _ = self.env.reset(seed=self.config.train.seed)
        else:
            self.episode_rng = self.env.unwrapped.np_random.bit_generator.state
            self.obs, _ = self.env.reset()
        self.episode_actions = []
        self.ep_return, self.ep_len = 0.0, 0
        self.noise_sequence = self._episode_noise()

    def _episode_noise(self) -> np.ndarray | None:
        """A pink-noise member's behaviour noise for the episode now starting, one row per
        step (drawn from its generator), as long as the env's episode limit; None: Gaussian."""
        if self.config.agent.noise_type != "pink":
            return None
        horizon = self.env.spec.max_episode_steps if self.env.spec else None
        steps = -(-(horizon or 1000) // self.config.env.action_repeat)
        return colored_noise(PINK, max(steps, 2), self.act_dim, self.rng)

    def behaviour_noise(self, sigma: float) -> np.ndarray:
        """This step's exploration noise, of std ``sigma``: Gaussian (TD3's), or the pink
        sequence's value at this step of the episode (:mod:`tatd3.noise`)."""
        if self.noise_sequence is None:
            return self.rng.normal(0.0, sigma, size=self.act_dim)
        if self.ep_len >= len(self.noise_sequence):  # an episode past the env's limit
            self.noise_sequence = np.concatenate([self.noise_sequence, self._episode_noise()])
        return sigma * self.noise_sequence[self.ep_len]

    def replay_episode(
        self, env_rng: dict | None, actions: np.ndarray, ended: bool = False
    ) -> None:
        """Rebuild the env mid-episode from a checkpoint: the same reset, the same actions;
        ``ended``: that episode ended at its last action (then the next one starts)."""
        self.env.reset(seed=self.config.train.seed)
        if env_rng is None:
            self.episode_rng = None
            self.obs, _ = self.env.reset(seed=self.config.train.seed)
        else:
            self.episode_rng = env_rng
            self.env.unwrapped.np_random.bit_generator.state = env_rng
            self.obs, _ = self.env.reset()
        self.episode_actions = []
        self.ep_return, self.ep_len = 0.0, 0
        for i, action in enumerate(actions):
            self.obs, _, terminated, truncated, info = self.env.step(action)
            self.episode_actions.append(action)
            self.ep_return += info["raw_reward"]
            self.ep_len += 1
            if terminated or truncated:
                if ended and i + 1 == len(actions):
                    self.reset_env()
                    return
                # The checkpoint was taken mid-episode, so the replay drifted from it (an env
                # whose episodes depend on more than their reset and actions; a checkpoint
                # made before Box2D worlds were fresh per episode). Stepping on would log an
                # episode of -100 a frame: this member starts its next episode instead.
                notices.warn(
                    f"tatd3: {self.run_dir.name}: the episode in progress at the checkpoint "
                    f"did not replay exactly (it ended at action {i + 1} of {len(actions)}); "
                    "it is dropped and a new episode starts"
                )
                self.reset_env()
                return

    def random_phase(self) -> bool:
        t = self.config.train
        if t.learning_starts_episodes is not None and (
            len(self.episode_returns) >= t.learning_starts_episodes
        ):
            return False
        return self.step < t.learning_starts

    def noise_std(self) -> float:
        a = self.config.agent
        return exploration_noise(
            a.noise_schedule, a.exploration_noise, a.exploration_noise_final,
            a.noise_decay_steps, self.step,
        )  # fmt: skip

    def budget_reached(self) -> bool:
        t = self.config.train
        if self.step >= t.total_steps:
            return True
        return t.max_episodes is not None and len(self.episode_returns) >= t.max_episodes

    # ------------------------------------------------------------ records
    def full_state(self, agent: TATD3Agent) -> dict:
        return {
            "kind": "full",
            "config": to_dict(self.config),
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "agent": agent.member_state_dict(self.row),
            "buffer": self.buffer.state_dict(),
            "rng": self.rng.bit_generator.state,
            "env_rng": self.episode_rng,
            "episode_actions": torch.as_tensor(
                np.asarray(self.episode_actions, np.float32).reshape(-1, self.act_dim)
            ),
            "noise_sequence": None
            if self.noise_sequence is None
            else torch.as_tensor(self.noise_sequence),  # fmt: skip
            "step": self.step,
            "env_steps": self.env_steps,
            "episode_returns": list(self.episode_returns),
            "episode_lengths": list(self.episode_lengths),
            "episode_end_steps": list(self.episode_end_steps),
            "episode_end_env_steps": list(self.episode_end_env_steps),
            "episode_end_wall": list(self.episode_end_wall),
            "evals": list(self.evals),
            "best_eval": self.best_eval,
            "wall_s": self.wall(),
            "cpu_s": self.cpu(),
            "machines": list(self.machines),
            "next_checkpoint": self.next_checkpoint,
            "mlflow_run_id": self.logger.run_id,
        }

    def policy_file(self, agent: TATD3Agent) -> dict:
        solo = agent if agent.fixed else agent.member_agent(self.row)
        best_q = self.config.agent.action_selection == "best_q"
        return policy_state(
            to_dict(self.config),
            self.obs_dim,
            self.act_dim,
            solo.actor.state_dict(),
            solo.critic.state_dict() if best_q else None,
            self.step,
        )

    def load(self, state: dict, agent: TATD3Agent) -> None:
        """Continue from a full checkpoint written by :meth:`full_state`."""
        agent.load_member_state_dict(self.row, state["agent"])
        self.buffer.load_state_dict(state["buffer"])
        self.rng.bit_generator.state = state["rng"]
        self.step = int(state["step"])
        self.env_steps = int(state["env_steps"])
        self.episode_returns = [float(r) for r in state["episode_returns"]]
        self.episode_lengths = [int(n) for n in state["episode_lengths"]]
        self.episode_end_steps = [int(n) for n in state["episode_end_steps"]]
        self.episode_end_env_steps = [int(n) for n in state["episode_end_env_steps"]]
        self.episode_end_wall = [float(w) for w in state["episode_end_wall"]]
        self.evals = list(state["evals"])
        self.best_eval = float(state["best_eval"])
        self.wall_before = float(state["wall_s"])
        self.cpu_before = None if state["cpu_s"] is None else float(state["cpu_s"])
        self.machines = list(state["machines"])
        self.next_checkpoint = int(state["next_checkpoint"])
        every = self.config.train.checkpoint_every
        if every != int(state["config"]["train"].get("checkpoint_every", every)):  # on resume
            self.next_checkpoint = (self.step // every + 1) * every
        self.recent.extend(self.episode_returns[-MEAN_WINDOW:])
        self.logger.resumed_from(self.env_steps)
        self.apply_schedule(agent)
        if self.budget_reached():
            # A finished member takes no more steps; its last episode's actions (which its
            # final state keeps) are not an episode in progress.
            self.episode_actions = []
            return
        # A finished member whose budget grew may have ended its last episode at its last
        # step: replayed, that episode ends where it did, and the next one starts.
        ended = bool(self.episode_end_steps) and self.episode_end_steps[-1] == self.step
        actions = state["episode_actions"].numpy()
        if self.state is MemberState.DIVERGED:
            # Its episode is abandoned (a revived member starts a new one): only its reset is
            # replayed, so the env's generator stands where it stood when it diverged.
            actions = actions[:0]
        self.replay_episode(state["env_rng"], actions, ended)
        if state.get("noise_sequence") is not None and not ended and self.ep_len == len(actions):
            self.noise_sequence = state["noise_sequence"].numpy()  # the replayed episode's

    def end_episode(self) -> None:
        self.episode_returns.append(self.ep_return)
        self.episode_lengths.append(self.ep_len)
        self.episode_end_steps.append(self.step)
        self.episode_end_env_steps.append(self.env_steps)
        self.episode_end_wall.append(self.wall())
        self.recent.append(self.ep_return)
        self.logger.log_metrics(
            {
                "train/episode_return": self.ep_return,
                "train/episode_length": self.ep_len,
                "train/return_mean100": float(np.mean(self.episode_returns[-MEAN_WINDOW:])),
            },
            self.env_steps,
        )

    def evaluate(self, agent: TATD3Agent) -> None:
        """Evaluate this member's policy now and record it (:meth:`record_eval`)."""
        t = self.config.train
        result = evaluate_policy(
            agent.member_policy(self.row), self.config.env, t.eval_episodes,
            t.seed + EVAL_SEED_OFFSET,
        )  # fmt: skip
        self.record_eval(result, agent)

    def record_eval(self, result: dict, agent: TATD3Agent) -> None:
        """Log an evaluation, keep the best policy, and tell ``report`` (may stop the run)."""
        if not math.isfinite(result["mean"]):
            raise NonFiniteError(f"evaluation return is {result['mean']} at step {self.step}")
        self.evals.append(
            {"step": self.step, "env_step": self.env_steps, "mean": result["mean"],
             "std": result["std"]}
        )  # fmt: skip
        self.logger.log_metrics(
            {"eval/mean": result["mean"], "eval/std": result["std"]}, self.env_steps
        )
        if self.config.train.keep_eval_policies:
            # Named by env frames, so a resumed run that replays this evaluation rewrites
            # the same file with the same weights.
            save_checkpoint(
                self.paths.eval_policy(self.env_steps),
                {
                    **self.policy_file(agent),
                    "env_step": self.env_steps,
                    "eval_mean": result["mean"],
                },
            )
        if result["mean"] > self.best_eval:
            self.best_eval = result["mean"]
            save_checkpoint(self.paths.best, self.policy_file(agent))
        if self.report is not None:
            self.report(Progress(self.step, self.env_steps, self.evals, self.episode_returns))

    def finish(self, agent: TATD3Agent) -> dict:
        """Final checkpoint, ``summary.json``, figure and video."""
        save_checkpoint(self.paths.final, self.full_state(agent))
        self.summary = build_summary(
            env_id=self.config.env.id,
            n_actors=self.config.agent.n_actors,
            seed=self.config.train.seed,
            total_steps=self.step,
            env_steps=self.env_steps,
            episode_returns=self.episode_returns,
            episode_end_env_steps=self.episode_end_env_steps,
            episode_end_wall=self.episode_end_wall,
            evals=self.evals,
            wall_s=self.wall(),
            cpu_s=self.cpu(),
            machines=self.machines,
            mlflow_run_id=self.logger.run_id,
            precision=self.config.agent.precision,  # what ran (agent.precision=auto resolved)
        )
        write_json(self.paths.summary, self.summary)
        self._write_outputs(agent)
        return self.summary

    def _write_outputs(self, agent: TATD3Agent) -> None:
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

            record_video(agent.member_policy(self.row), cfg.env, self.paths.video, seed=0)


def write_resolved_config(config: Config, path: Path) -> None:
    """The run's resolved config as YAML (``config.yaml`` in the run directory)."""
    import yaml

    atomic_write_text(path, yaml.safe_dump(to_dict(config), sort_keys=False))
