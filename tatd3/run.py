"""The run folder: its paths, the policy checkpoint, ``summary.json`` and old-file upgrades.

This module is the one owner of what a run directory holds (``docs/design.md``, "Run
directory"). Training, evaluation, the tracker, ``tatd3 publish`` and the SB3
baseline all build and read these files through it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tatd3.checkpoint import load_checkpoint

SOLVED_THRESHOLD = 300.0
MEAN_WINDOW = 100

CHECKPOINTS = "checkpoints"
LATEST = "latest.pt"
BEST = "best.pt"
FINAL = "final.pt"
EVAL_POLICY_DIR = "evals"  # under checkpoints/, with train.keep_eval_policies
PENDING_LATEST = ".pending-latest.pt"  # a population's staged checkpoint (see write_population)
POPULATION = "population.json"
SUMMARY = "summary.json"
CONFIG = "config.yaml"
CURVE = "learning_curve.png"
VALIDATION_PLAN = "validation_plan.json"  # a validation dir's (tatd3 best validate=true)
VALIDATION_TESTS = "validation_test.json"  # a validation run's test episodes, once finished
VIDEO = "video.gif"


@dataclass(frozen=True)
class RunPaths:
    """Where each file of a run directory lives."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def checkpoints(self) -> Path:
        return self.root / CHECKPOINTS

    @property
    def latest(self) -> Path:
        """Full state at the last checkpoint: what ``resume=`` continues from."""
        return self.checkpoints / LATEST

    @property
    def pending_latest(self) -> Path:
        return self.checkpoints / PENDING_LATEST

    def checkpoint_at(self, step: int) -> Path:
        """The member checkpoint of a population's consistent ``step``: the staged file when
        the population was killed between committing the step and renaming it."""
        pending = self.pending_latest
        if pending.is_file() and int(load_checkpoint(pending)["step"]) == step:
            return pending
        return self.latest

    @property
    def best(self) -> Path:
        """The policy of the best evaluation so far."""
        return self.checkpoints / BEST

    @property
    def final(self) -> Path:
        """Full state at the end of the run."""
        return self.checkpoints / FINAL

    @property
    def eval_policies(self) -> Path:
        return self.checkpoints / EVAL_POLICY_DIR

    def eval_policy(self, env_steps: int) -> Path:
        """The policy kept at an evaluation, named by env frames (stable across resume)."""
        return self.eval_policies / f"{env_steps:09d}.pt"

    @property
    def summary(self) -> Path:
        return self.root / SUMMARY

    @property
    def config(self) -> Path:
        return self.root / CONFIG

    @property
    def curve(self) -> Path:
        return self.root / CURVE

    @property
    def video(self) -> Path:
        return self.root / VIDEO

    @property
    def hydra(self) -> Path:
        return self.root / ".hydra"


# --------------------------------------------------------------------------- checkpoints
def policy_state(
    config: dict, obs_dim: int, act_dim: int, actor: dict, critic: dict | None, step: int
) -> dict:
    """The policy checkpoint (``best.pt``, ``policy.pt``): actor weights, critic for best_q."""
    state = {
        "kind": "policy",
        "config": config,
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "actor": actor,
        "step": step,
    }
    if config["agent"]["action_selection"] == "best_q":
        assert critic is not None, "best_q selection needs the critic in the policy file"
        state["critic"] = critic
    return state


def policy_from_full(full: dict) -> dict:
    """The policy checkpoint of a full training state (``latest.pt``, ``final.pt``)."""
    agent = full["agent"]
    return policy_state(
        full["config"],
        full["obs_dim"],
        full["act_dim"],
        agent["actor"],
        agent.get("critic"),
        full["step"],
    )


def upgrade(state: dict) -> dict:
    """Bring a checkpoint written by an older tatd3 up to the current format, in place.

    Before env frames were counted, one agent step was one frame; before episode wall
    times were kept, there are none (``wall_s_to_300`` is then null).
    """
    if state.get("kind") != "full":
        return state
    import torch

    state.setdefault("env_steps", state["step"])
    # Before mid-episode checkpoints: every checkpoint was taken at an episode boundary.
    state.setdefault("episode_actions", torch.zeros(0, int(state["act_dim"])))
    state.setdefault("episode_end_env_steps", list(state["episode_end_steps"]))
    state.setdefault("episode_end_wall", [])
    state.setdefault("cpu_s", None)  # before CPU seconds were kept: unknown
    state.setdefault("machines", [None])  # before machines were kept: one not recorded
    return state


def load_state(path: Path) -> dict:
    """Load any tatd3 checkpoint (full or policy), upgraded to the current format."""
    return upgrade(load_checkpoint(path))


# --------------------------------------------------------------------------- summary
def episodes_to_threshold(returns: list[float], threshold: float = SOLVED_THRESHOLD) -> int | None:
    """First episode (1-based) at which the 100-episode training mean reached ``threshold``."""
    if len(returns) < MEAN_WINDOW:
        return None
    means = np.convolve(returns, np.ones(MEAN_WINDOW) / MEAN_WINDOW, mode="valid")
    hits = np.nonzero(means >= threshold)[0]
    return int(hits[0]) + MEAN_WINDOW if len(hits) else None


def solved_at(returns: list[float], end_env_steps: list[int], end_wall: list[float]) -> dict:
    """summary.json's ``episodes_to_300``, ``env_steps_to_300`` and ``wall_s_to_300``.

    ``end_env_steps`` and ``end_wall`` are the frame count and wall seconds at each episode's
    end; ``end_wall`` may be shorter (checkpoints from before it was kept): then no wall time.
    """
    episode = episodes_to_threshold(returns)
    if episode is None:
        return {"episodes_to_300": None, "env_steps_to_300": None, "wall_s_to_300": None}
    return {
        "episodes_to_300": episode,
        "env_steps_to_300": end_env_steps[episode - 1],
        "wall_s_to_300": end_wall[episode - 1] if len(end_wall) == len(returns) else None,
    }


def build_summary(
    *,
    env_id: str,
    n_actors: int | str,
    seed: int,
    total_steps: int,
    env_steps: int,
    episode_returns: list[float],
    episode_end_env_steps: list[int],
    episode_end_wall: list[float],
    evals: list[dict],
    wall_s: float,
    mlflow_run_id: str | None,
    cpu_s: float | None = None,
    machines: list[str | None] | None = None,
    **extra,
) -> dict:
    """The ``summary.json`` dict: the contract keys, the frame counts and the eval history."""
    wall = max(float(wall_s), 1e-9)
    return {
        "env_id": env_id,
        "n_actors": n_actors,
        "seed": seed,
        "total_steps": total_steps,
        "env_steps": env_steps,
        "episodes": len(episode_returns),
        "final_eval_mean": evals[-1]["mean"] if evals else None,
        "final_eval_std": evals[-1]["std"] if evals else None,
        "best_eval_mean": max((e["mean"] for e in evals), default=None),
        "wall_s": float(wall_s),
        "cpu_s": None if cpu_s is None else float(cpu_s),
        "machines": list(machines or []),
        "steps_per_s": total_steps / wall,
        "env_steps_per_s": env_steps / wall,
        "mlflow_run_id": mlflow_run_id,
        **solved_at(episode_returns, episode_end_env_steps, episode_end_wall),
        **extra,
        # Every episode's return (what a sweep's training-mean objective measures).
        "episode_returns": [float(r) for r in episode_returns],
        "evals": evals,
    }


def summary_of_state(state: dict, **extra) -> dict:
    """:func:`build_summary` of a full checkpoint (an unfinished run's progress)."""
    state = upgrade(state)
    cfg = state["config"]
    return build_summary(
        env_id=cfg["env"]["id"],
        n_actors=cfg["agent"]["n_actors"],
        seed=cfg["train"]["seed"],
        total_steps=int(state["step"]),
        env_steps=int(state["env_steps"]),
        episode_returns=state["episode_returns"],
        episode_end_env_steps=state["episode_end_env_steps"],
        episode_end_wall=state["episode_end_wall"],
        evals=state["evals"],
        wall_s=float(state["wall_s"]),
        cpu_s=state["cpu_s"],
        machines=state["machines"],
        mlflow_run_id=state["mlflow_run_id"],
        **extra,
    )


# --------------------------------------------------------------------------- populations
# A population member's states in ``population.json``: running (its checkpoint is at the
# manifest's step); diverged (PBT: its losses became NaN, its checkpoint is at the step and
# the next round copies a good member over it); or closed: finished (``final.pt``), stopped
# early (a pruned trial) or failed (training diverged; no final checkpoint). A resume
# continues the running and diverged members, and the finished ones when it extends their
# budget; the others stay as they were.
CLOSED_STATES = ("finished", "stopped", "failed")


def write_population(population_dir: Path, members, step: int, extra: dict | None = None) -> None:
    """``population.json``: the members' run dirs, their states and the consistent step.

    A population checkpoint first stages every running member's ``.pending-latest.pt``,
    then commits ``step`` here, then renames the staged files to ``latest.pt``; so whatever
    a kill interrupts, each member has a file at the committed step.
    """
    from tatd3.checkpoint import write_json

    population_dir = Path(population_dir)
    entries = []
    for m in members:
        state, reason = m.state.value, m.reason
        entries.append(
            {
                "dir": os.path.relpath(Path(m.run_dir).resolve(), population_dir.resolve()),
                "seed": m.config.train.seed,
                "state": state,
                "steps": m.step,  # its own (a member that waited or joined has fewer)
                "summary": m.summary if state == "finished" else None,
                # Why a member stopped early (pruned), failed or diverged (a loss that became
                # NaN): a failed one has no final checkpoint; a diverged one (PBT) has its
                # checkpoint, and waits for a round.
                "reason": reason if state in ("failed", "diverged", "stopped") else None,
            }
        )
    manifest = {"step": step, "members": entries}
    if extra is not None:
        manifest["extra"] = extra
    write_json(population_dir / POPULATION, manifest)


def population_in_progress(population_dir: Path) -> bool:
    """A population has started in ``population_dir`` and not every member has finished."""
    if not (Path(population_dir) / POPULATION).is_file():
        return False
    manifest = read_population(population_dir)
    return manifest["step"] > 0 and any(m["state"] != "finished" for m in manifest["members"])


def read_population(population_dir: Path) -> dict:
    """The manifest :func:`write_population` wrote, or a one-line error."""
    import json

    from tatd3.errors import UserError

    path = Path(population_dir) / POPULATION
    if not path.is_file():
        raise UserError(f"resume={str(population_dir)!r} holds no population (looked for {path})")
    try:
        manifest = json.loads(path.read_text())
        entries = manifest["members"]
        fields_ok = isinstance(manifest["step"], int) and all(
            isinstance(e, dict) and {"dir", "state"} <= e.keys() for e in entries
        )
    except (ValueError, KeyError, TypeError):
        fields_ok = False
    if not fields_ok:
        raise UserError(
            f"{str(path)!r} is not a population manifest (damaged); it cannot be resumed"
        )
    return manifest


LOCK = ".lock"


class RunLock:
    """An exclusive ``flock`` on a run directory for a run's whole life: one writer."""

    def __init__(self, run_dir: Path) -> None:
        import fcntl

        from tatd3.errors import UserError

        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        self.path = run_dir / LOCK
        self.file = open(self.path, "a+")  # noqa: SIM115 - held until release()
        try:
            fcntl.flock(self.file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.file.seek(0)
            holder = self.file.read().strip() or "another process"
            self.file.close()
            raise UserError(
                f"run dir {str(run_dir)!r} is in use by {holder}; allowed: one tatd3 process "
                "per run dir (wait for it, or stop it first)"
            ) from None
        self.file.seek(0)
        self.file.truncate()
        self.file.write(f"tatd3 pid {os.getpid()}\n")
        self.file.flush()

    def release(self) -> None:
        self.file.truncate(0)  # no stale pid for the next writer's message
        self.file.close()

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def holds_run(run_dir: Path) -> bool:
    """Whether ``run_dir`` already holds a run (checkpoints, a summary or a population)."""
    paths = RunPaths(run_dir)
    return paths.checkpoints.exists() or paths.summary.exists() or is_population(run_dir)


def is_population(run_dir: Path) -> bool:
    """Whether ``run_dir`` is a population's directory (it holds ``population.json``)."""
    return (Path(run_dir) / POPULATION).is_file()
