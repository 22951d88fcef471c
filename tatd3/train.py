"""The training loop: ``train(config, run_dir, report=...) -> metrics``, and populations.

``tatd3 train`` and every sweep trial call :func:`train`. It collects experience, updates
the agent, evaluates every ``train.eval_every`` steps (calling ``report(step, mean)`` so a
sweep can prune), checkpoints and writes ``summary.json``.

:func:`train_population` runs the same loop for P members in lockstep: each member has its
own env, replay buffer, RNG streams, counters, run directory and tracker, and all of them
learn through one stacked agent (:class:`tatd3.agent.TATD3Agent` with P members). A solo
run is the case P = 1, and it runs exactly the ops it ran before populations existed.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from tatd3.agent import Batch, MemberGroup, TATD3Agent, resolve_device
from tatd3.buffer import ReplayBuffer
from tatd3.checkpoint import atomic_write_text, save_checkpoint, write_json
from tatd3.config import Config, from_dict, scheduled_agent, to_dict
from tatd3.envs import make_env
from tatd3.errors import UserError
from tatd3.evaluation import evaluate_policy
from tatd3.logger import NullLogger, RunLogger
from tatd3.masking import mask_uri
from tatd3.process import (
    StopAtCheckpoint,
    default_threads,
    machine_name,
    running_clock,
    stop_requested,
)
from tatd3.run import (
    MEAN_WINDOW,
    POPULATION,
    RunPaths,
    build_summary,
    episodes_to_threshold,  # noqa: F401 - part of this module's API since the start
    load_state,
    policy_state,
    read_population,
    solved_at,  # noqa: F401
    write_population,
)
from tatd3.schedules import exploration_noise, lr_factor

EVAL_SEED_OFFSET = 1_000_000
# The status line (train.progress=false) gives the rate over its last few lines: at the default
# checkpoint interval, the last ten minutes or so of a walker run on a CPU.
STATUS_WINDOW = 5

Report = Callable[[int, float], None]


def window_rate(points: deque, now: float, step: int, since: int = 0) -> float | None:
    """Steps per second from the oldest of ``points`` (``(time, step)`` pairs, a bounded
    deque) to now, which then joins them. Points before step ``since`` (where learning starts:
    random actions are many times faster than learning steps) drop out first; None while no
    point is left to time from."""
    while points and points[0][1] < since:
        points.popleft()
    if not points:
        points.append((now, step))
        return None
    t0, s0 = points[0]
    points.append((now, step))
    return (step - s0) / max(now - t0, 1e-9)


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


STUCK_SPREAD = 1.0  # returns within this of each other over MEAN_WINDOW episodes: stuck


def stuck_note(returns_by_member: dict[str, list[float]]) -> str:
    """The members whose last ``MEAN_WINDOW`` episodes all returned within ``STUCK_SPREAD``
    of each other: a policy that does the same thing every episode (falls at once, or
    stands until the time limit), which more training rarely mends. Empty if none."""
    stuck = []
    for name, returns in returns_by_member.items():
        last = returns[-MEAN_WINDOW:]
        if len(last) == MEAN_WINDOW and max(last) - min(last) < STUCK_SPREAD:
            stuck.append(f"{name} at {np.mean(last):.1f}")
    if not stuck:
        return ""
    return f"stuck (the same return for {MEAN_WINDOW} episodes): " + ", ".join(stuck)


class Member:
    """One run of a population (or the solo run): everything it owns but the agent."""

    def __init__(
        self, index: int, config: Config, run_dir: Path, report: Report | None, logger: RunLogger
    ) -> None:
        self.index = index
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
        self.obs: np.ndarray | None = None
        self.ep_return, self.ep_len = 0.0, 0
        self.recent: deque = deque(maxlen=MEAN_WINDOW)
        self.done = False  # reached its budget (or was stopped): no more steps
        self.stopped: StopTraining | None = None  # why a population stopped it early
        self.failed: str | None = None  # why a population member failed (NaN loss, say)
        self.terminal = False  # the last step ended an episode
        self.summary: dict | None = None
        self.schedule_steps = {e["step"] for e in t.schedule}
        self.apply_schedule(None)  # a step-0 entry holds from the start

    def apply_schedule(self, agent: TATD3Agent | None) -> bool:
        """Give this member the agent values ``train.schedule`` sets up to its current step
        (and the agent too, once it exists); True when they changed."""
        schedule = self.config.train.schedule
        new = scheduled_agent(self.config.agent, schedule, self.step) if schedule else None
        if new is None or new == self.config.agent:
            return False
        self.config = dataclasses.replace(self.config, agent=new)
        if agent is not None:
            agent.set_member_config(self.index, new)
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

    def replay_episode(self, env_rng: dict | None, actions: np.ndarray) -> None:
        """Rebuild the env mid-episode from a checkpoint: the same reset, the same actions."""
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
                # The checkpoint was taken mid-episode, so the replay drifted from it (an env
                # whose episodes depend on more than their reset and actions; a checkpoint
                # made before Box2D worlds were fresh per episode). Stepping on would log an
                # episode of -100 a frame: this member starts its next episode instead.
                print(
                    f"tatd3: {self.run_dir.name}: the episode in progress at the checkpoint "
                    f"did not replay exactly (it ended at action {i + 1} of {len(actions)}); "
                    "it is dropped and a new episode starts",
                    file=sys.stderr,
                )
                self.reset_env()
                return

    def random_phase(self) -> bool:
        return self.step < self.config.train.learning_starts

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
            "config": saved_config(self.config),
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "agent": agent.member_state_dict(self.index),
            "buffer": self.buffer.state_dict(),
            "rng": self.rng.bit_generator.state,
            "env_rng": self.episode_rng,
            "episode_actions": torch.as_tensor(
                np.asarray(self.episode_actions, np.float32).reshape(-1, self.act_dim)
            ),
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
        solo = agent.member_agent(self.index) if agent.n_members > 1 else agent
        best_q = self.config.agent.action_selection == "best_q"
        return policy_state(
            saved_config(self.config),
            self.obs_dim,
            self.act_dim,
            solo.actor.state_dict(),
            solo.critic.state_dict() if best_q else None,
            self.step,
        )

    def load(self, state: dict, agent: TATD3Agent) -> None:
        """Continue from a full checkpoint written by :meth:`full_state`."""
        agent.load_member_state_dict(self.index, state["agent"])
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
        self.replay_episode(state["env_rng"], state["episode_actions"].numpy())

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
            self.report(self.step, result["mean"])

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

            record_video(agent.member_policy(self.index), cfg.env, self.paths.video, seed=0)


class Trainer:
    """P members in lockstep, one stacked agent; :meth:`run` is the loop."""

    def __init__(
        self,
        members: list[Member],
        population_dir: Path | None = None,
        member_checkpoints: bool = False,
        status: bool = False,
    ) -> None:
        """``population_dir``: where a population's manifest goes. Without one, a population
        checkpoints only with ``member_checkpoints``: each member's own ``latest.pt``
        (a sweep's members are independent trials; a re-queued one continues from it).
        ``status``: where no progress bar runs (``train.progress=false``), print one plain
        line at each checkpoint (a log file's view of a long run)."""
        self.members = members
        self.population_dir = population_dir
        self.member_checkpoints = member_checkpoints
        self.status = status and not members[0].config.train.progress
        first = members[0].config
        torch.set_num_threads(first.train.threads or default_threads())
        self.device = resolve_device(first.device)
        cfgs = [m.config.agent for m in members]
        seeds = [m.config.train.seed for m in members]
        solo = len(members) == 1
        self.agent = TATD3Agent(
            members[0].obs_dim,
            members[0].act_dim,
            cfgs[0] if solo else cfgs,
            self.device,
            seeds[0] if solo else seeds,
        )
        self.step = 0  # lockstep agent steps of this process (members may have more)
        self._batch = None
        # More state to commit with each population checkpoint (PBT's rounds).
        self.manifest_extra: Callable[[], dict] | None = None
        # More to say in the status line (PBT's rounds and leader).
        self.status_extra: Callable[[], str] | None = None

    @property
    def solo(self) -> bool:
        return len(self.members) == 1

    def replace_member(self, p: int, member: Member) -> None:
        """Put a fresh member in slot ``p`` (a sweep refilling a finished or pruned slot)."""
        assert not self.solo and member.index == p
        self.agent.reset_member(p, member.config.agent, member.config.train.seed)
        self.members[p] = member
        self._batch = None  # batch sizes may have changed
        self.put_on_grid(member)
        member.start_clocks()
        member.reset_env()

    def put_on_grid(self, member: Member) -> None:
        """``member`` checkpoints next when the population does: ``next_checkpoint`` counts
        this process's lockstep steps, which a member that joined (or was continued from a
        checkpoint) does not share."""
        every = member.config.train.checkpoint_every
        member.next_checkpoint = (self.step // every + 1) * every

    # ------------------------------------------------------------ checkpoints
    def checkpoint(self) -> None:
        """Every member's ``latest.pt``; for a population, then its manifest; then the status
        line where one is printed."""
        self._save_checkpoint()
        if self.status:
            print(self.status_line(), flush=True)

    def _save_checkpoint(self) -> None:
        for m in self.members:
            if not m.done:
                m.logger.sync()  # the store holds at least what the checkpoint holds
        if self.solo:
            member = self.members[0]
            save_checkpoint(member.paths.latest, member.full_state(self.agent))
            return
        if self.population_dir is None:
            if self.member_checkpoints:
                for m in self.members:
                    if not m.done:
                        save_checkpoint(m.paths.latest, m.full_state(self.agent))
            return
        # Stage every member's file, commit the step in the manifest, then rename: a kill
        # at any point leaves one consistent set (see tatd3.run.read_population).
        running = [m for m in self.members if not m.done]
        for m in running:
            save_checkpoint(m.paths.pending_latest, m.full_state(self.agent))
        extra = self.manifest_extra() if self.manifest_extra else None
        write_population(self.population_dir, self.members, self.step, extra)
        for m in running:
            os.replace(m.paths.pending_latest, m.paths.latest)

    def _load_member(self, m: Member, path: Path) -> None:
        """``m`` from the checkpoint at ``path``; one whose content does not fit (a key
        missing, a tensor of the wrong shape: damaged, or not this run's) is a one-line
        :class:`UserError` that names it."""
        state = load_state(path)
        try:
            m.load(state, self.agent)
        except (KeyError, ValueError, TypeError, IndexError, RuntimeError) as exc:
            reason = " ".join([type(exc).__name__, *str(exc).strip().splitlines()[:1]])
            raise UserError(
                f"checkpoint={str(path)!r} cannot be resumed: {reason[:160]} "
                "(damaged, or written for another run)"
            ) from None

    def load(self) -> None:
        """Continue every member from its checkpoint (the population's consistent set)."""
        if self.solo:
            member = self.members[0]
            self._load_member(member, latest_checkpoint(member.run_dir))
            self.step = member.step
            return
        manifest = read_population(self.population_dir)
        self.step = int(manifest["step"])
        for m, entry in zip(self.members, manifest["members"], strict=True):
            if entry["state"] == "finished":
                self._load_member(m, m.paths.final)
                m.done, m.summary = True, entry["summary"]
                m.logger.leave()  # closed before the resume: it stays as it was
            elif entry["state"] == "stopped":
                m.done, m.stopped = True, StopTraining("stopped before the resume")
                m.logger.leave()
            else:
                self._load_member(m, m.paths.checkpoint_at(self.step))

    # ------------------------------------------------------------ pieces
    def _actions(self) -> list[np.ndarray]:
        members = self.members
        if self.solo:
            m = members[0]
            if m.random_phase():
                return [m.rng.uniform(-1.0, 1.0, m.act_dim).astype(np.float32)]
            return [self.agent.explore(m.obs, m.noise_std(), m.rng)]
        greedy = None
        if any(not m.done and not m.random_phase() for m in members):
            # A member that is done takes no action (its row is dropped): zeros stand in for
            # its observation, which a member resumed as finished or stopped does not have.
            obs = [np.zeros(m.obs_dim, np.float32) if m.done else m.obs for m in members]
            greedy = self.agent.policy(np.stack(obs)[:, None])[:, 0]
        actions = []
        for p, m in enumerate(members):
            if m.done:
                actions.append(None)
            elif m.random_phase():
                actions.append(m.rng.uniform(-1.0, 1.0, m.act_dim).astype(np.float32))
            else:
                sigma = m.noise_std()
                action = greedy[p]
                if sigma > 0:
                    action = action + m.rng.normal(0.0, sigma, size=action.shape)
                actions.append(np.clip(action, -1.0, 1.0).astype(np.float32))
        return actions

    def _sample(self) -> Batch | list[MemberGroup]:
        """Each learning member's minibatch from its own buffer (grouped by batch size)."""
        members = self.members
        if self.solo:
            m = members[0]
            return m.buffer.sample(m.config.agent.batch_size, self.device)
        if self._batch is None:
            self._batch = PopulationBatch(members, self.device)
        return self._batch.sample([not m.done and not m.random_phase() for m in members])

    def _learn(self) -> None:
        members = self.members
        active = np.array(
            [not m.done and m.step >= m.config.train.learning_starts for m in members]
        )
        if not active.any():
            return
        if any(m.config.agent.lr_schedule != "constant" for m in members):
            factors = [
                lr_factor(m.config.agent.lr_schedule, m.step, m.config.train.total_steps)
                for m in members
            ]
            self.agent.set_lr_factor(factors[0] if self.solo else factors)
        for _ in range(members[0].config.train.utd):
            if self.solo:
                self.agent.update(self._sample())
            else:
                self.agent.update(self._sample(), active)

    def _evaluate(self, due: list[Member]) -> None:
        for m in due:
            t = m.config.train
            result = evaluate_policy(
                self.agent.member_policy(m.index),
                m.config.env,
                t.eval_episodes,
                t.seed + EVAL_SEED_OFFSET,
            )
            try:
                m.record_eval(result, self.agent)
            except StopTraining as stop:
                if self.solo:
                    raise
                self._stop_member(m, stop)
            except NonFiniteError as exc:
                if self.solo:
                    raise
                self._fail_member(m, str(exc))

    def _fail_member(self, m: Member, reason: str) -> None:
        # One member's NaN does not end a population: it fails, the others go on.
        m.done = True
        m.failed = reason
        m.logger.finish("FAILED", error=reason)

    def _stop_member(self, m: Member, stop: StopTraining) -> None:
        # A pruned member of a population: its run closes, the others go on.
        m.done = True
        m.stopped = stop
        m.logger.finish(stop.status, error=str(stop) or None)

    def _log_training(self, sps: float) -> None:
        agent = self.agent
        critic, actor, q = (
            np.atleast_1d(t.cpu().numpy())
            for t in (agent.last_critic_loss, agent.last_actor_loss, agent.last_q_mean)
        )
        for p, m in enumerate(self.members):
            if m.done:
                continue
            losses = {
                "train/critic_loss": float(critic[p]),
                "train/actor_loss": float(actor[p]),
                "train/q_mean": float(q[p]),
            }
            bad = [name for name, value in losses.items() if not math.isfinite(value)]
            if bad:
                reason = f"{bad[0]} became {losses[bad[0]]} at step {m.step}"
                if self.solo:
                    raise NonFiniteError(reason)
                self._fail_member(m, reason)
                continue
            if m.step <= m.config.train.learning_starts:
                losses = {}
            m.logger.log_metrics({**losses, "train/steps_per_s": sps}, m.env_steps)

    # ------------------------------------------------------------ loop
    def start(self) -> None:
        """Start the clocks and every member's first episode (or its replayed one)."""
        now = running_clock()
        for m in self.members:
            m.start_clocks()
            if m.obs is None and not m.done:
                m.reset_env()
        self._window = deque([(now, self.step)], maxlen=1)  # since the last log line
        # Where the last few status lines stood: their rate is the recent one, not one since
        # the process started (inflated by the fast random-action steps before learning).
        self._status_points = deque([(now, self.step)], maxlen=STATUS_WINDOW)
        self._sps = 0.0

    def run(self) -> list[dict]:
        """Train every member to its budget; return their summaries."""
        members = self.members
        first = members[0].config.train
        from tatd3.process import bf16_warning, native_bf16

        warning = bf16_warning((m.config.agent.precision for m in members), native_bf16())
        if warning:
            print(warning, file=sys.stderr, flush=True)
        self.start()
        bar = tqdm(
            total=max(m.config.train.total_steps for m in members),
            initial=self.step,
            disable=not first.progress,
            desc="train" if self.solo else f"population of {len(members)}",
            unit="step",
            mininterval=1.0,
            dynamic_ncols=True,
        )
        try:
            while any(not m.done for m in members):
                self.iteration(bar)
                if self.step % 100 == 0:
                    bar.update(self.step - bar.n)
            bar.update(self.step - bar.n)
        finally:
            bar.close()
            for m in members:
                m.env.close()
        return [m.summary for m in members]

    def iteration(self, bar=None) -> None:
        """One agent step of every running member: act, store, learn, log, evaluate,
        end episodes, finish members, checkpoint."""
        members = self.members
        first = members[0].config.train
        for m in members:
            if m.step in m.schedule_steps and not m.done and m.apply_schedule(self.agent):
                self._batch = None  # its batch size may have changed
        for m, action in zip(members, self._actions(), strict=True):
            if action is None:
                continue
            next_obs, reward, terminated, truncated, info = m.env.step(action)
            m.buffer.add(m.obs, action, reward, next_obs, terminated)
            m.episode_actions.append(action)
            m.ep_return += info["raw_reward"]
            m.ep_len += 1
            m.step += 1
            m.env_steps += info["frames"]
            m.obs = next_obs
            m.terminal = terminated or truncated
        self.step += 1
        self._learn()
        if self.step % first.log_every == 0:
            now = running_clock()
            self._sps = window_rate(self._window, now, self.step)
            self._log_training(self._sps)
        due = [m for m in members if not m.done and m.step % m.config.train.eval_every == 0]
        if due:
            self._evaluate(due)
        stop = stop_requested()  # SIGUSR1: checkpoint now (a solo run: at its episode end)
        stopped = False
        for m in members:
            if m.done or not m.terminal:
                continue
            m.end_episode()
            if self.solo and (self.step >= m.next_checkpoint or stop):
                stopped = stop
                # A solo run checkpoints at episode boundaries, as it always did.
                every = m.config.train.checkpoint_every
                m.next_checkpoint = (self.step // every + 1) * every
                m.episode_rng = m.env.unwrapped.np_random.bit_generator.state
                m.episode_actions = []
                self.checkpoint()
            if bar is not None:
                bar.set_postfix(
                    ep=len(m.episode_returns), ret=f"{m.ep_return:.1f}",
                    mean100=f"{np.mean(m.recent):.1f}", sps=f"{self._sps:.0f}", refresh=False,
                )  # fmt: skip
            if not m.budget_reached():
                m.reset_env()
        for m in members:
            if not m.done and m.budget_reached():
                self._finish(m)
        if not self.solo and (self.step >= self._next_checkpoint() or stop):
            every = first.checkpoint_every
            for m in members:
                m.next_checkpoint = (self.step // every + 1) * every
            if any(not m.done for m in members):
                self.checkpoint()
                stopped = stop
        if stopped and any(not m.done for m in members):
            raise StopAtCheckpoint(f"stopped at a checkpoint on SIGUSR1 (step {self.step})")

    def status_line(self) -> str:
        """Where the run stands: steps, the rate since the status line ``STATUS_WINDOW`` lines
        back (since the process started, before that), a time left at that rate, the training
        means and last evaluations of the members still running."""
        running = [m for m in self.members if not m.done]
        starts = max((m.config.train.learning_starts for m in running), default=0)
        rate = window_rate(self._status_points, running_clock(), self.step, since=starts)
        left = 0.0
        for m in running:
            t = m.config.train
            steps = t.total_steps - m.step
            if t.max_episodes is not None and m.episode_lengths:
                recent = m.episode_lengths[-MEAN_WINDOW:]
                steps = min(steps, (t.max_episodes - len(m.episode_returns)) * np.mean(recent))
            left = max(left, steps)
        seconds = left / rate if rate else None
        if seconds is None:
            eta = "-"
        elif seconds < 5400:
            eta = f"{seconds / 60:.0f} min"
        else:
            eta = f"{seconds / 3600:.1f} h"
        total = max(m.config.train.total_steps for m in self.members)
        line = f"{time.strftime('%Y-%m-%dT%H:%M:%S')} step {self.step}/{total}"
        if not self.solo:
            line += f", {len(running)}/{len(self.members)} members running"
        if rate is None:  # the random-action steps' rate would promise far too little
            line += ", time left once learning steps are timed"
        else:
            line += f", {rate * max(len(running), 1):.1f} member-steps/s, about {eta} left"

        def spread(values: list[float]) -> str:
            if len(values) == 1:
                return f"{values[0]:.1f}"
            return f"median {np.median(values):.1f} ({min(values):.1f} to {max(values):.1f})"

        episodes = [len(m.episode_returns) for m in running]
        if episodes:
            line += f"; episodes {min(episodes)}" + (
                f"-{max(episodes)}" if max(episodes) != min(episodes) else ""
            )
        means = [float(np.mean(m.recent)) for m in running if m.recent]
        if means:
            line += f"; 100-ep training mean {spread(means)}"
        evals = [m.evals[-1]["mean"] for m in running if m.evals]
        if evals:
            line += f"; last eval {spread(evals)}"
        stuck = stuck_note({m.paths.root.name: m.episode_returns for m in running})
        if stuck:
            line += f"; {stuck}"
        # A validation's members train several trials' configs: which one leads, so far.
        by_trial: dict[str, list[float]] = {}
        for m in running:
            trial = m.config.tags.get("validate_trial")
            if trial is not None and m.evals:
                by_trial.setdefault(str(trial), []).append(m.evals[-1]["mean"])
        if len(by_trial) > 1:
            order = sorted(by_trial, key=lambda t: (len(t), t))
            line += "; last eval median by trial: " + ", ".join(
                f"{t} {np.median(by_trial[t]):.1f}" for t in order
            )
        if self.status_extra:
            line += f"; {self.status_extra()}"
        return line + "; checkpoint written"

    def _next_checkpoint(self) -> int:
        return min(m.next_checkpoint for m in self.members)

    def _finish(self, m: Member) -> None:
        if not m.evals or m.evals[-1]["step"] != m.step:
            self._evaluate([m])
        if m.done:  # stopped by its own last report
            return
        m.done = True
        m.finish(self.agent)
        m.logger.log_run_outputs(m.run_dir)
        if not self.solo:
            m.logger.finish("FINISHED")


class PopulationBatch:
    """Preallocated minibatch arrays that members sample into, one set per batch size.

    Members sharing a batch size form one group, ``(G, b, ...)``; the agent runs each
    group's forward on its members' rows of the stacked ensemble and one backward for all,
    so member p's gradient is its own batch's, and no rows are computed for padding. Only
    members that learn this step are sampled and computed (not those still collecting
    random experience, nor finished ones). Each member draws its indices from its own
    buffer's generator, exactly as a solo run of it would.
    """

    def __init__(self, members: list[Member], device: torch.device) -> None:
        from tatd3.buffer import FIELDS

        self.members, self.device = members, device
        first = members[0].buffer
        self.by_size: dict[int, list[int]] = {}
        for p, m in enumerate(members):
            self.by_size.setdefault(m.config.agent.batch_size, []).append(p)
        self.arrays = {
            b: {
                name: np.zeros((len(ps), b, *getattr(first, name).shape[1:]), np.float32)
                for name in FIELDS
            }
            for b, ps in self.by_size.items()
        }
        self.tensors = {
            b: {name: torch.from_numpy(a) for name, a in arrays.items()}
            for b, arrays in self.arrays.items()
        }

    def sample(self, sampling: list[bool]) -> Batch | list[MemberGroup]:
        """The sampling members' minibatches: one ``(P, B, ...)`` batch when that is every
        member at one batch size, else one group per batch size."""
        groups = []
        for b, ps in self.by_size.items():
            chosen = [p for p in ps if sampling[p]]
            for row, p in enumerate(chosen):
                self.members[p].buffer.sample_into(b, self.arrays[b], row)
            if chosen:
                n = len(chosen)
                tensors = {k: v[:n] for k, v in self.tensors[b].items()}
                if self.device.type != "cpu":
                    tensors = {k: v.to(self.device, non_blocking=True) for k, v in tensors.items()}
                groups.append(MemberGroup(chosen, Batch(**tensors)))
        groups.sort(key=lambda g: g.members[0])
        if len(groups) == 1 and len(groups[0].members) == len(self.members):
            return groups[0].batch
        return groups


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
    status: bool = False,
) -> dict:
    """Run one training run in ``run_dir`` and return its ``summary.json`` contents.

    ``report(step, eval_mean)`` is called after every evaluation; it may raise
    :class:`StopTraining` to end the run early. With ``resume=True`` the run continues
    from ``run_dir/checkpoints/latest.pt`` and ends exactly where an uninterrupted run
    would have.
    """
    logger = logger or NullLogger()
    try:
        member = Member(0, config, run_dir, report, logger)
        trainer = Trainer([member], status=status)
        if resume:
            trainer.load()
        else:
            write_resolved_config(config, RunPaths(run_dir).config)
        summary = trainer.run()[0]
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


def train_population(
    configs: list[Config],
    population_dir: Path,
    run_dirs: list[Path],
    reports: list[Report | None] | None = None,
    loggers: list[RunLogger] | None = None,
    resume: bool = False,
    status: bool = False,
) -> list[dict]:
    """Train P members in lockstep in one process; return their summaries.

    Member p writes a normal run directory ``run_dirs[p]`` (checkpoints in the solo format,
    so each resumes, evaluates and publishes on its own) and has its own tracker. The
    population's ``population.json`` in ``population_dir`` says which checkpoint step is
    consistent across members; ``resume=True`` continues all of them from it exactly.
    A member whose ``report`` raises :class:`StopTraining` stops (its run closes KILLED)
    while the others go on.
    """
    from tatd3.population import check_shared

    check_shared(configs)
    p = len(configs)
    reports = reports or [None] * p
    loggers = loggers or [NullLogger() for _ in range(p)]
    members = [
        Member(i, c, d, r, lg)
        for i, (c, d, r, lg) in enumerate(zip(configs, run_dirs, reports, loggers, strict=True))
    ]
    # Members that had finished or stopped before this resume: whatever goes wrong now, their
    # runs keep the status they had (a failed resume is not theirs to report).
    closed = set()
    if resume and (Path(population_dir) / POPULATION).is_file():
        entries = read_population(Path(population_dir))["members"]
        closed = {i for i, e in enumerate(entries) if e["state"] in ("finished", "stopped")}

    def close(status: str, error: str) -> None:
        for m in members:
            if m.index in closed:
                if not m.done:  # not loaded yet: load() would have left it
                    m.logger.leave()
            elif not m.done:
                m.logger.finish(status, error=error)

    try:
        trainer = Trainer(members, Path(population_dir), status=status)
        if resume:
            trainer.load()
        else:
            for m in members:
                write_resolved_config(m.config, m.paths.config)
            write_population(Path(population_dir), members, 0)
        summaries = trainer.run()
        write_population(Path(population_dir), members, trainer.step)
    except KeyboardInterrupt:
        close("KILLED", "interrupted")
        raise
    except BaseException as exc:
        close("FAILED", f"{type(exc).__name__}: {exc}")
        raise
    return summaries
