"""Population-based training (Jaderberg et al. 2017) in one process, as one stacked agent.

The seed paper's future work asks for "dynamic adjustment of hyperparameters, such as
learning rates and noise levels" during training. A ``mode: pbt`` spec trains
``pbt.population`` members in lockstep; every ``pbt.interval`` env frames, each member in
the bottom ``quantile`` (ranked by its last evaluation) copies a top member's weights and
optimizer state (its own replay buffer stays unless ``copy_buffer``), then perturbs each
searched value by a factor from ``perturb`` or, with probability ``resample``, draws it
again from its distribution.

A PBT run is one Optuna study with one trial per member, so the storage, ``tatd3 best``
and ``tatd3 report`` work on it. Each member's hyperparameters are logged to MLflow as
``pbt/<key>`` metrics over frames; the lineage (who copied whom, when) is ``lineage.csv``
and ``lineage.png``. The population checkpoints and resumes exactly: the PBT state (its
generator, the lineage, every member's schedule) is saved with the population manifest.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import optuna

from tatd3.member import Member, MemberState
from tatd3.run import is_population, read_population, write_population
from tatd3.sweep.objective import SweepContext, format_value, trial_overrides, trial_value
from tatd3.sweep.study import create_study
from tatd3.tracking import make_logger
from tatd3.trainer import Hooks, Trainer

LINEAGE_CSV = "lineage.csv"
LINEAGE_PNG = "lineage.png"


def _sample(dist, rng: np.random.Generator):
    """A fresh draw from a spec distribution (for resample)."""
    if dist.type == "categorical":
        return dist.choices[int(rng.integers(len(dist.choices)))]
    low, high = float(dist.low), float(dist.high)
    value = (
        math.exp(rng.uniform(math.log(low), math.log(high))) if dist.log else rng.uniform(low, high)
    )
    return int(round(value)) if dist.type == "int" else float(value)


def _perturb(dist, value, factors: list[float], rng: np.random.Generator):
    """``value`` times a factor picked at random, kept inside the distribution's bounds."""
    if dist.type == "categorical":
        # No order to move along: step to a neighbouring choice, or stay.
        i = dist.choices.index(value) if value in dist.choices else 0
        j = int(np.clip(i + rng.integers(-1, 2), 0, len(dist.choices) - 1))
        return dist.choices[j]
    new = float(np.clip(value * float(rng.choice(factors)), dist.low, dist.high))
    return int(round(new)) if dist.type == "int" else new


def _short(value) -> str:
    """A value for a log line: floats to 3 significant digits."""
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def _agent_values(config) -> dict:
    agent = dataclasses.asdict(config.agent)
    return {f"agent.{k}": v for k, v in agent.items()}


class PbtRun:
    """The members, their trials and the exploit/explore rounds."""

    def __init__(self, ctx: SweepContext) -> None:
        self.ctx, self.spec, self.pbt = ctx, ctx.spec, ctx.spec.pbt
        self.study = create_study(ctx)
        self.dir = Path(ctx.out_dir) / ctx.study_name / "pbt"
        self.rng = np.random.default_rng(self.pbt.seed)
        self.lineage: list[dict] = []
        self.rounds = 0
        if is_population(self.dir):
            self._resume()
        else:
            self._start()

    # ------------------------------------------------------------ members
    def _member(self, p: int, trial_number: int, overrides: list[str], run_id=None) -> Member:
        ctx = self.ctx
        config = ctx.make_config(
            [*overrides, f"train.seed={p}", f"train.threads={ctx.threads}", "train.progress=false"]
        )
        run_dir = self.dir / f"m{p}"
        tags = {
            "study": ctx.study_name,
            "trial": str(trial_number),
            "pbt_member": str(p),
            "run_name": f"pbt-m{p}",
            "command": ctx.command,
            **({"study_run_id": ctx.parent_run_id} if ctx.parent_run_id else {}),
        }
        logger = make_logger(config, run_dir, run_id=run_id, tags=tags, experiment=ctx.experiment)
        return Member(p, config, run_dir, None, logger)

    def _start(self) -> None:
        members, self.trials, self.history = [], [], []
        for p in range(self.pbt.population):
            trial = self.study.ask()
            params = {key: dist.suggest(trial) for key, dist in self.spec.params.items()}
            overrides = trial_overrides(self.ctx, params)
            trial.set_user_attr("overrides", list(overrides))
            trial.set_user_attr("pbt_member", p)
            member = self._member(p, trial.number, overrides)
            if member.logger.run_id is not None:
                trial.set_user_attr("mlflow_run_id", member.logger.run_id)
            members.append(member)
            self.trials.append(trial.number)
            self.history.append([{"step": 0, **params}])
        self.trainer = Trainer(members, self.dir, status=True, hooks=self._hooks())

    def _resume(self) -> None:
        from tatd3.config import from_dict
        from tatd3.run import RunPaths, load_state

        manifest = read_population(self.dir)
        saved = manifest["extra"]
        self.trials, self.history = saved["trials"], saved["history"]
        self.lineage, self.rounds = saved["lineage"], saved["rounds"]
        self.rng.bit_generator.state = saved["rng"]
        by_number = {t.number: t for t in self.study.get_trials(deepcopy=False)}
        members = []
        for p, entry in enumerate(manifest["members"]):
            paths = RunPaths(self.dir / entry["dir"])
            finished = entry["state"] == "finished"
            state = load_state(paths.final if finished else paths.checkpoint_at(manifest["step"]))
            overrides = trial_overrides(self.ctx, by_number[self.trials[p]].params)
            member = self._member(p, self.trials[p], overrides, state["mlflow_run_id"])
            # The values PBT gave the member are in its checkpoint, not in its overrides.
            member.config = dataclasses.replace(
                member.config, agent=from_dict(state["config"]).agent
            )
            members.append(member)
        self.trainer = Trainer(members, self.dir, status=True, hooks=self._hooks())
        self.trainer.load()

    def _hooks(self) -> Hooks:
        # A status line per checkpoint with the rounds; a diverged member waits for the
        # next round.
        return Hooks(manifest_extra=self.state, status_extra=self.status, revivable=True)

    def state(self) -> dict:
        """What a checkpoint must hold to resume the rounds exactly."""
        return {
            "trials": self.trials,
            "history": self.history,
            "lineage": self.lineage,
            "rounds": self.rounds,
            "rng": self.rng.bit_generator.state,
        }

    def status(self) -> str:
        """The status line's PBT part: rounds so far, copies, and the member that leads."""
        members = self.trainer.members
        line = f"PBT round {self.rounds}, {len(self.lineage)} copies"
        scored = [(m.evals[-1]["mean"], p) for p, m in enumerate(members) if m.evals]
        if scored:
            score, p = max(scored)
            agent = _agent_values(members[p].config)
            values = ", ".join(
                f"{key.split('.', 1)[1]} {_short(agent[key])}" for key in self.spec.params
            )
            line += f"; leader m{p} (last eval {score:.1f}: {values})"
        return line

    # ------------------------------------------------------------ rounds
    def interval_steps(self) -> int:
        repeat = self.trainer.members[0].config.env.action_repeat
        return max(1, self.pbt.interval // repeat)

    def exploit_explore(self) -> None:
        """One round among the members still in the game: those training, and the diverged
        ones, which rank below every other (so truncation selection replaces them first).
        A member whose budget has ended (or that was stopped) neither copies nor is copied.
        No round until every training member has an evaluation."""
        members = self.trainer.members
        diverged = [m.state is MemberState.DIVERGED for m in members]
        live = [p for p, m in enumerate(members) if not m.done or diverged[p]]
        if len(live) < 2 or any(not diverged[p] and not members[p].evals for p in live):
            return
        scores = [
            -math.inf if diverged[p] else m.evals[-1]["mean"] if m.evals else None
            for p, m in enumerate(members)
        ]
        order = [live[i] for i in np.argsort([scores[p] for p in live])]
        n = max(1, int(len(live) * self.pbt.quantile))
        bottom = order[:n]
        top = [p for p in order[-n:] if not diverged[p]]
        if not top:
            return
        self.rounds += 1
        for dst in bottom:
            src = int(self.rng.choice(top))
            self._copy(src, int(dst), scores)
        for m in members:
            values = {key: _agent_values(m.config)[key] for key in self.spec.params}
            m.logger.log_metrics({f"pbt/{k}": float(v) for k, v in values.items()}, m.env_steps)

    def _copy(self, src: int, dst: int, scores: list[float]) -> None:
        members = self.trainer.members
        source, target = members[src], members[dst]
        self.trainer.exploit(src, dst, self.pbt.copy_buffer)
        old = _agent_values(source.config)
        new = {}
        for key, dist in self.spec.params.items():
            if self.rng.random() < self.pbt.resample:
                new[key] = _sample(dist, self.rng)
            else:
                factors = self.pbt.perturb.get(key, [0.8, 1.25])
                new[key] = _perturb(dist, old[key], factors, self.rng)
        values = {key.split(".", 1)[1]: value for key, value in new.items()}
        self.trainer.set_member_agent(dst, dataclasses.replace(source.config.agent, **values))
        step = target.step
        self.history[dst] = [*self.history[src], {"step": step, **new}]
        self.lineage.append(
            {
                "round": self.rounds,
                "step": step,
                "env_step": target.env_steps,
                "member": dst,
                "parent": src,
                "member_score": scores[dst],
                "parent_score": scores[src],
                **{k: format_value(v) for k, v in new.items()},
            }
        )

    # ------------------------------------------------------------ run
    def run(self) -> None:
        trainer = self.trainer
        trainer.start()
        every = self.interval_steps()
        while any(not m.done for m in trainer.members):
            trainer.iteration()
            if trainer.step % every == 0:
                self.exploit_explore()
        # The manifest records the end (each member finished, with its summary), so that a
        # rerun finds a finished PBT and does not train or tell its trials again.
        write_population(self.dir, trainer.members, trainer.step, self.state())
        self._finish()

    def _finish(self) -> None:
        import pandas as pd

        spec = self.spec
        self.dir.mkdir(parents=True, exist_ok=True)  # every member may end before a checkpoint
        lineage = pd.DataFrame(self.lineage)
        csv = self.dir / LINEAGE_CSV
        lineage.to_csv(csv, index=False)
        png = lineage_figure(self.lineage, self.trainer.members, self.dir / LINEAGE_PNG)
        self.study.set_user_attr("pbt_lineage", self.lineage)
        for m in self.trainer.members:
            if m.state is MemberState.DIVERGED:  # no round revived it before the end
                m.logger.finish("FAILED", error=m.reason)
        told = {t.number for t in self.study.get_trials(deepcopy=False) if t.state.is_finished()}
        for p, m in enumerate(self.trainer.members):
            if self.trials[p] in told:  # a rerun of a finished PBT
                continue
            trial = _running_trial(self.study, self.trials[p])
            trial.set_user_attr(
                "final_params", {key: _agent_values(m.config)[key] for key in spec.params}
            )
            trial.set_user_attr("schedule", self.history[p])
            value = trial_value(spec, [m.summary], [m.config]) if m.summary else None
            state = (
                optuna.trial.TrialState.COMPLETE
                if value is not None
                else optuna.trial.TrialState.FAIL
            )
            self.study.tell(self.trials[p], value, state=state)
            result = {"objective": value} if value is not None else {}
            m.logger.set_result(result, {"trial_state": state.name})
            if p == 0:
                m.logger.log_artifact(csv)
                m.logger.log_artifact(png)


def _running_trial(study: optuna.Study, number: int) -> optuna.Trial:
    # Optuna hands out Trial objects only from ask(); a resumed run needs one for a trial
    # it asked before the kill, to set user attrs before telling it.
    frozen = next(t for t in study.get_trials(deepcopy=False) if t.number == number)
    return optuna.trial.Trial(study, frozen._trial_id)


def lineage_figure(lineage: list[dict], members, path: Path) -> Path:
    """Each member's eval curve, and an arrow for every copy (parent -> member)."""
    from tatd3.plots import lineage_png

    curves = {
        f"m{m.index}": ([e["env_step"] for e in m.evals], [e["mean"] for e in m.evals])
        for m in members
    }
    return lineage_png(curves, lineage, len(members), path)
