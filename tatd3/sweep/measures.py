"""What a sweep's objective measures: one number per run, so far or at its end.

Each measure is the quantity a protocol reports, computed the same way on a run in
progress (what a trial reports to the pruner at each evaluation) and on a finished run (the
trial's value), so rungs compare like with like. ``sweeps/README.md`` documents them.

- ``last_k_mean``, ``best``, ``final``: the deterministic evaluations (mean of the last
  ``k``, or of all where there are fewer; the best; the last one) so far;
- ``eval_auc``: the area under the evaluation curve, as the mean of every evaluation so far;
- ``train_mean_at_episode``: the ``window``-episode mean of the training returns at episode
  ``episode`` (the seed paper's measure), so far: at the latest episode up to it;
- ``frames_to_threshold``: env frames to the first evaluation at or above ``threshold``,
  censored at the budget. A run that has not got there is worth the budget's frames plus
  its shortfall (``threshold`` minus its best evaluation): it ranks below every run that got
  there, and among those that did not, by its best evaluation. Smaller is better.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tatd3.errors import UnreachedMeasure, UserError
from tatd3.progress import Progress

EVAL_MEASURES = ("last_k_mean", "best", "final", "eval_auc", "frames_to_threshold")
MEASURES = (*EVAL_MEASURES, "train_mean_at_episode")
ACROSS_SEEDS = ("mean", "quantile")


@dataclass(frozen=True)
class Measure:
    """A spec's ``objective``: the measure and how a trial's seeds combine."""

    aggregate: str = "last_k_mean"
    k: int = 3
    episode: int | None = None
    window: int = 100
    threshold: float | None = None
    direction: str = "maximize"
    across_seeds: str = "mean"
    quantile: float = 0.25
    frame_budget: int | None = None
    """frames_to_threshold: where every trial is censored (default: each run's own budget,
    which must then be the same across the space)."""

    @classmethod
    def of(cls, spec) -> Measure:
        """The measure of a :class:`~tatd3.sweep.spec.SweepSpec` or of the dict a study
        stored (``study.user_attrs["spec"]``; older studies stored only some keys)."""
        get = spec.get if isinstance(spec, dict) else lambda key, default: getattr(spec, key)
        return cls(
            aggregate=get("aggregate", "last_k_mean"),
            k=int(get("k", 3)),
            episode=get("episode", None),
            window=int(get("window", 100)),
            threshold=get("threshold", None),
            direction=get("direction", "maximize"),
            across_seeds=get("across_seeds", "mean"),
            quantile=float(get("quantile", 0.25)),
            frame_budget=get("frame_budget", None),
        )

    # ------------------------------------------------------------------ values
    def value(self, progress: Progress, frame_budget: int) -> float | None:
        """The measure of a run so far (None while it has nothing to measure yet: no
        evaluation, or no episode ended). ``frame_budget``: where ``frames_to_threshold``
        censors (:func:`frame_budget`)."""
        if self.aggregate == "train_mean_at_episode":
            if progress.episode_returns is None:
                raise UserError(
                    "a run's summary.json has no episode_returns (written before they were "
                    "kept): its training mean cannot be measured from it"
                )
            returns = progress.episode_returns[: self.episode]
            return float(np.mean(returns[-self.window :])) if returns else None
        means = [float(e["mean"]) for e in progress.evals]
        if not means:
            return None
        if self.aggregate == "best":
            return max(means)
        if self.aggregate == "final":
            return means[-1]
        if self.aggregate == "eval_auc":
            return float(np.mean(means))
        if self.aggregate == "frames_to_threshold":
            hit = next((e for e in progress.evals if e["mean"] >= self.threshold), None)
            if hit is not None:
                return float(hit["env_step"])
            budget = self.frame_budget if self.frame_budget is not None else frame_budget
            return float(budget) + (self.threshold - max(means))
        return float(np.mean(means[-self.k :]))

    def final(self, progress: Progress, frame_budget: int) -> float | None:
        """The measure of a finished run: :meth:`value`, where the run reached the point it
        is measured at. A run that ended before ``episode`` episodes (its step cap bound
        first) raises :class:`~tatd3.errors.UnreachedMeasure`: its mean so far would be
        reported as the mean at an episode it never reached."""
        if self.aggregate == "train_mean_at_episode" and progress.episode_returns is not None:
            ended = len(progress.episode_returns)
            if ended < self.episode:
                raise UnreachedMeasure(
                    f"the run ended after {ended} episode{'s' * (ended != 1)} ({progress.step} "
                    f"steps), before objective.episode={self.episode}: its step budget bound "
                    "first"
                )
        return self.value(progress, frame_budget)

    def across(self, values: list[float]) -> float:
        """A trial's value from its seeds' values: their mean, or their pessimistic
        ``quantile`` (the lower one where larger is better, the upper one where smaller is)."""
        if self.across_seeds == "mean" or len(values) == 1:
            return float(np.mean(values))
        q = self.quantile if self.direction == "maximize" else 1.0 - self.quantile
        return float(np.quantile(values, q))

    def name(self) -> str:
        """What the trial's value is, for Optuna's dashboard and the tables."""
        if self.aggregate == "train_mean_at_episode":
            text = f"train/episode_return ({self.window}-episode mean at episode {self.episode})"
        elif self.aggregate == "frames_to_threshold":
            text = f"env frames to eval/mean >= {self.threshold:g} (censored)"
        elif self.aggregate == "eval_auc":
            text = "eval/mean (mean of all: area under the curve)"
        else:
            how = {"last_k_mean": f"last {self.k}", "best": "best", "final": "final"}
            text = f"eval/mean ({how[self.aggregate]})"
        if self.across_seeds == "quantile":
            text += f", seeds' {self.quantile:g} quantile"
        return text

    # ------------------------------------------------------------------ checks
    def check(self, where: str) -> None:
        """The objective's fields fit together: one line naming the field if not."""

        def refuse(message: str) -> None:
            raise UserError(f"{where}: {message}")

        if self.aggregate == "train_mean_at_episode":
            episode = self.episode
            if not isinstance(episode, int) or isinstance(episode, bool) or episode < 1:
                refuse(f"objective.episode={self.episode!r} is invalid; allowed: an integer >= 1")
            if self.window < 1:
                refuse(f"objective.window={self.window!r} is invalid; allowed: an integer >= 1")
        elif self.episode is not None:
            refuse("objective.episode needs aggregate: train_mean_at_episode")
        if self.aggregate == "frames_to_threshold":
            if isinstance(self.threshold, bool) or not isinstance(self.threshold, int | float):
                refuse(f"objective.threshold={self.threshold!r} is invalid; allowed: a number")
            if self.direction != "minimize":
                refuse(
                    f"objective.direction={self.direction!r} is invalid for frames_to_threshold; "
                    "allowed: minimize (fewer frames is better)"
                )
            budget = self.frame_budget
            if budget is not None and (not isinstance(budget, int) or budget < 1):
                refuse(f"objective.frame_budget={budget!r} is invalid; allowed: an integer >= 1")
        elif self.threshold is not None or self.frame_budget is not None:
            which = "threshold" if self.threshold is not None else "frame_budget"
            refuse(f"objective.{which} needs aggregate: frames_to_threshold")
        if self.across_seeds not in ACROSS_SEEDS:
            refuse(
                f"objective.across_seeds={self.across_seeds!r} is invalid; "
                f"allowed: {', '.join(ACROSS_SEEDS)}"
            )
        if not 0.0 <= self.quantile <= 1.0:
            refuse(f"objective.quantile={self.quantile!r} is invalid; allowed: a number in [0, 1]")

    def check_reachable(self, config, where: str) -> None:
        """Refuse, in one line, an objective that a trial's budget cannot reach."""
        t = config.train
        if self.aggregate == "train_mean_at_episode":
            if t.max_episodes is None or t.max_episodes < self.episode:
                raise UserError(
                    f"{where}: objective.episode={self.episode} needs train.max_episodes >= "
                    f"{self.episode}, got {t.max_episodes} (a step budget cannot promise "
                    "that episode)"
                )
            if t.total_steps < self.episode:
                raise UserError(
                    f"{where}: objective.episode={self.episode} cannot be reached in "
                    f"train.total_steps={t.total_steps} (an episode takes at least one step)"
                )
        elif self.aggregate == "frames_to_threshold" and self.frame_budget is not None:
            if frame_budget(config) > self.frame_budget:
                raise UserError(
                    f"{where}: objective.frame_budget={self.frame_budget} is below a trial's "
                    f"{frame_budget(config)} frames (train.total_steps x env.action_repeat); "
                    f"allowed: {frame_budget(config)} or more"
                )


def frame_budget(config) -> int:
    """The most env frames a run of ``config`` can take: where frames are censored."""
    return int(config.train.total_steps) * int(config.env.action_repeat)
