"""The plain status line a long run prints at each checkpoint (``train.progress=false``):
where it stands, how fast it goes, how long it has left, and which members are stuck."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from tatd3.process import running_clock
from tatd3.run import MEAN_WINDOW

if TYPE_CHECKING:
    from tatd3.member import Member

# The rate is over the last few status lines: at the default checkpoint interval, the last
# ten minutes or so of a walker run on a CPU.
STATUS_WINDOW = 5
STUCK_SPREAD = 1.0  # returns within this of each other over MEAN_WINDOW episodes: stuck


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


def status_line(
    members: list[Member],
    step: int,
    points: deque,
    extra: Callable[[], str] | None = None,
) -> str:
    """Where the run stands: steps, the rate since the status line ``STATUS_WINDOW`` lines
    back (``points``; since the process started, before that), a time left at that rate,
    the training means and last evaluations of the members still running, and ``extra()``."""
    running = [m for m in members if not m.done]
    starts = max((m.config.train.learning_starts for m in running), default=0)
    rate = window_rate(points, running_clock(), step, since=starts)
    total = step + steps_left(running)  # whichever budget binds
    line = f"{time.strftime('%Y-%m-%dT%H:%M:%S')} step {step}/{total}"
    if len(members) > 1:
        line += f", {len(running)}/{len(members)} members running"
    if rate is None:  # the random-action steps' rate would promise far too little
        line += ", time left once learning steps are timed"
    else:
        eta = _time_left(running, rate)
        line += f", {rate * max(len(running), 1):.1f} member-steps/s, about {eta} left"
    parts = [
        _progress(running),
        stuck_note({m.paths.root.name: m.episode_returns for m in running}),
    ]
    parts += [_leading_trials(running), extra() if extra else ""]
    line += "".join(f"; {part}" for part in parts if part)
    return line + "; checkpoint written"


def steps_left(running: list[Member]) -> int:
    """Lockstep steps until the last running member's budget ends, whichever binds: its
    steps, or its episodes at the mean length of its last 100 (less the episode in
    progress's steps so far)."""
    left = 0.0
    for m in running:
        t = m.config.train
        steps = t.total_steps - m.step
        if t.max_episodes is not None and m.episode_lengths:
            recent = float(np.mean(m.episode_lengths[-MEAN_WINDOW:]))
            episodes = t.max_episodes - len(m.episode_returns)
            steps = min(steps, max(1.0, episodes * recent - m.ep_len))
        left = max(left, steps)
    return round(left)


def _time_left(running: list[Member], rate: float) -> str:
    """The time until the last running member's budget ends, at ``rate`` steps/s."""
    left = steps_left(running)
    seconds = left / rate if rate else None
    if seconds is None:
        return "-"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _spread(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"median {np.median(values):.1f} ({min(values):.1f} to {max(values):.1f})"


def _progress(running: list[Member]) -> str:
    """Episodes, 100-episode training means and last evaluations of the running members."""
    parts = []
    episodes = [len(m.episode_returns) for m in running]
    if episodes:
        lo, hi = min(episodes), max(episodes)
        parts.append(f"episodes {lo}" + (f"-{hi}" if hi != lo else ""))
    means = [float(np.mean(m.recent)) for m in running if m.recent]
    if means:
        parts.append(f"100-ep training mean {_spread(means)}")
    evals = [m.evals[-1]["mean"] for m in running if m.evals]
    if evals:
        parts.append(f"last eval {_spread(evals)}")
    return "; ".join(parts)


def _leading_trials(running: list[Member]) -> str:
    """A validation's members train several trials' configs: which one leads, so far."""
    by_trial: dict[str, list[float]] = {}
    for m in running:
        trial = m.config.tags.get("validate_trial")
        if trial is not None and m.evals:
            by_trial.setdefault(str(trial), []).append(m.evals[-1]["mean"])
    if len(by_trial) <= 1:
        return ""
    order = sorted(by_trial, key=lambda t: (len(t), t))
    return "last eval median by trial: " + ", ".join(
        f"{t} {np.median(by_trial[t]):.1f}" for t in order
    )
