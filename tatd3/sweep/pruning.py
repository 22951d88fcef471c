"""The pruners a spec names, and successive halving whose rungs compare trials that reach them
together.

Optuna's ``SuccessiveHalvingPruner`` compares a trial at a rung with the trials that have
already *asked* at that rung (its ``completed_rung_<k>`` system attrs). Trials of a lockstep
population reach a rung in the same iteration and ask one after the other, so the first to
ask competes with itself alone and is always promoted, the second with two, and so on: which
trials survive depends on the order of the population's slots. Here a rung's competitors are
every other trial that has *reported* a value at or past the rung's step (running, pruned or
complete; not failed), whether or not it has asked yet; a population asks only once every
trial's evaluations of the iteration are reported (``tatd3.sweep.population``). Where trials
reach a rung one at a time (``population=1``), the competitors are the same as Optuna's.
"""

from __future__ import annotations

import math

import optuna
from optuna.study import StudyDirection
from optuna.trial import FrozenTrial, TrialState

from tatd3.errors import UserError


def rung_key(rung: int) -> str:
    """The system attr a trial's value at rung ``rung`` is kept in (Optuna's own name, so a
    study started with Optuna's pruner goes on with the same rungs)."""
    return f"completed_rung_{rung}"


def value_at(trial: FrozenTrial, rung: int, step: int) -> float | None:
    """``trial``'s value at the rung: the one it recorded there, else its first report at
    or past ``step``; None if it has not got there."""
    if rung_key(rung) in trial.system_attrs:
        return trial.system_attrs[rung_key(rung)]
    at = [s for s in trial.intermediate_values if s >= step]
    return trial.intermediate_values[min(at)] if at else None


def promotable(value: float, competing: list[float], factor: int, direction) -> bool:
    """In the top 1/``factor`` of ``competing`` (which holds ``value``); with fewer than
    ``factor`` competitors, only the best is."""
    ranked = sorted(competing, reverse=direction == StudyDirection.MAXIMIZE)
    keep = max(1, len(ranked) // factor)
    better = ranked[keep - 1]
    return value >= better if direction == StudyDirection.MAXIMIZE else value <= better


class LockstepHalvingPruner(optuna.pruners.SuccessiveHalvingPruner):
    """``SuccessiveHalvingPruner``'s options and rungs; the competitors are every trial that
    has reported at the rung (module docstring). ``min_resource="auto"`` is Optuna's."""

    def prune(self, study: optuna.Study, trial: FrozenTrial) -> bool:
        if self._min_resource is None:  # "auto": estimated from finished trials
            return super().prune(study, trial)
        step = trial.last_step
        if step is None:
            return False
        value = trial.intermediate_values[step]
        rung = sum(1 for k in trial.system_attrs if k.startswith("completed_rung_"))
        others = None
        while True:
            at = self._min_resource * self._reduction_factor ** (
                self._min_early_stopping_rate + rung
            )
            if step < at:
                return False
            if math.isnan(value):
                return True
            if others is None:
                others = [
                    t for t in study.get_trials(deepcopy=False)
                    if t.number != trial.number and t.state != TrialState.FAIL
                ]  # fmt: skip
            study._storage.set_trial_system_attr(trial._trial_id, rung_key(rung), value)
            competing = [value]
            for t in others:
                v = value_at(t, rung, at)
                if v is not None and not math.isnan(v):
                    competing.append(v)
            if len(competing) <= self._bootstrap_count:
                return True
            if not promotable(value, competing, self._reduction_factor, study.direction):
                return True
            rung += 1


# The pruners a spec names (`pruner.name`).
PRUNER_CLASSES = {
    "median": optuna.pruners.MedianPruner,
    "percentile": optuna.pruners.PercentilePruner,
    "halving": LockstepHalvingPruner,  # a rung compares every trial that has reached it
    "hyperband": optuna.pruners.HyperbandPruner,
    "none": optuna.pruners.NopPruner,
}


class SparingControl(optuna.pruners.BasePruner):
    """``pruner``, whose answer the spec's ``control`` (user attr ``control``) ignores: the
    point every trial is compared with runs to the end, whatever it reports. The control
    still asks, so that each pruner records its value at a rung where it keeps its
    competitors (Optuna's halving and hyperband: ``completed_rung_<k>``)."""

    def __init__(self, pruner: optuna.pruners.BasePruner) -> None:
        self.pruner = pruner

    def prune(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> bool:
        pruned = self.pruner.prune(study, trial)
        return pruned and not trial.user_attrs.get("control")


def make_pruner(cfg: dict) -> optuna.pruners.BasePruner:
    """The spec's pruner (``none`` never prunes), which never prunes the control."""
    kwargs = {k: v for k, v in cfg.items() if k != "name"}
    return SparingControl(build("pruner", PRUNER_CLASSES, cfg["name"], kwargs))


def build(kind: str, classes: dict, name: str, kwargs: dict):
    # A misspelt option of the spec's sampler/pruner is the user's mistake: one line.
    try:
        return classes[name](**kwargs)
    except TypeError as exc:
        raise UserError(f"{kind} {name}: {exc}") from None
