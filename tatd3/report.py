"""``tatd3 report``: the notebooks' figures and tables as PNGs and a ``report.md``."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from tatd3 import analysis
from tatd3.errors import UserError
from tatd3.plots import agg_figure, lineage_png

REPORT_KEYS = {
    "out": "reports",
    "experiment": "",
    "study": "",
    "group_by": "agent.n_actors",
    "storage": "",
    "env": "",
}


def _savefig(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    if fig.canvas.manager is not None:  # a pyplot figure (Optuna's): out of pyplot's registry
        import matplotlib.pyplot as plt

        plt.close(fig)
    return path


# Each figure of the runs: the metric, its file and what it shows. The fall diagnostics
# (tatd3.diagnostics) are drawn where the runs logged them.
RUN_FIGURES = (
    (analysis.EVAL, "eval_curves.png", "deterministic evaluation return"),
    (analysis.EPISODE, "train_curves.png", "training episode return"),
    ("diag/q_bias", "q_bias_curves.png", "critic estimate - return seen (diag/q_bias)"),
    ("diag/action_saturation", "saturation_curves.png", "share of actions at |a| >= 0.99"),
    ("train/critic_grad_norm", "critic_grad_curves.png", "critic gradient norm"),
)


def run_figures(out: Path, experiment: str, group_by: str, env: str) -> list[str]:
    """Learning curves (and the fall diagnostics, where logged) by group, and the summary
    table, for the tracked training runs."""
    params = {"env.id": env} if env else None
    runs = analysis.load_runs(experiment=experiment or None, params=params)
    history = analysis.load_histories(runs["run_id"], [key for key, _, _ in RUN_FIGURES])
    lines = [f"## Runs grouped by `{group_by}`", ""]
    for key, name, label in RUN_FIGURES:
        if not (history["key"] == key).any():
            continue
        table = analysis.curves(runs, history, key, group_by)
        fig, ax = agg_figure((8, 4.5))
        analysis.plot_curves(table, ax, title=f"{label}: mean and 95% bootstrap CI", ylabel=label)
        _savefig(fig, out / name)
        lines += [f"![{label}]({name})", ""]
    summary = analysis.summary_table(runs, history, group_by)
    lines += [analysis.markdown_table(summary), ""]
    summary.to_csv(out / "summary.csv", index=False)
    return lines


# What the importances figure computes, said beside it: they differ from a table computed over
# another set of trials (a rung's, with pruned ones) or with another evaluator's seed.
IMPORTANCES_NOTE = (
    "*Importances: Optuna's default evaluator, PED-ANOVA (how much each param matters for "
    "reaching the best trials' values, not how much of the objective's variance it "
    "explains), over the {n} completed trials only, as optuna-dashboard computes them; "
    "pruned trials' reports do not count. With few trials they are noise.*"
)


def study_figures(out: Path, study_name: str, storage: str) -> list[str]:
    """Optuna's figures for one study: history, importances, parallel coordinates, slices.

    Optuna draws them with pyplot, on the backend in use (``tatd3 report`` sets Agg).
    """
    import optuna
    from optuna.visualization import matplotlib as ovm

    from tatd3.sweep.study import load_study

    study = load_study(storage, study_name)
    complete = [t for t in study.get_trials() if t.state == optuna.trial.TrialState.COMPLETE]
    if not complete:
        raise UserError(f"study={study_name!r} has no completed trial to plot")
    lines = [f"## Study `{study_name}`", ""]
    plots = [
        ("history", ovm.plot_optimization_history),
        ("parallel", ovm.plot_parallel_coordinate),
        ("slice", ovm.plot_slice),
    ]
    if len(complete) >= 2:
        plots.insert(1, ("importances", ovm.plot_param_importances))
    for name, plot in plots:
        try:
            ax = plot(study)
        except (ValueError, RuntimeError) as exc:  # e.g. importances with a constant objective
            lines += [f"*{name}: not available ({exc})*", ""]
            continue
        fig = (ax.flat[0] if hasattr(ax, "flat") else ax).figure
        path = _savefig(fig, out / f"study_{study_name}_{name}.png")
        lines += [f"![{name}]({path.name})", ""]
        if name == "importances":
            lines += [IMPORTANCES_NOTE.format(n=len(complete)), ""]
    trials = study.get_trials(deepcopy=False)
    if any("population_slot" in t.user_attrs for t in trials):
        lines += [
            f"![slots]({slots_figure(trials, out / f'study_{study_name}_slots.png').name})",
            "",
        ]
    if any("schedule" in t.user_attrs for t in trials):
        lines += pbt_figures(study, trials, out, study_name)
    return lines + _top_trials(study)


def _top_trials(study) -> list[str]:
    """The study's ten best trials as a markdown table, with a heading line."""
    import pandas as pd

    from tatd3.sweep.study import best_table

    rows = [
        {
            "trial": r["trial"],
            "value": r["value"],
            "state": r["state"],
            **{k: str(v) for k, v in r["params"].items()},
        }
        for r in best_table(study, 10)
    ]
    return ["Top trials:", "", analysis.markdown_table(pd.DataFrame(rows), digits=4), ""]


def slots_figure(trials, path: Path) -> Path:
    """A population sweep over time: one row per slot, a bar per trial, by its state."""
    colors = {"COMPLETE": "tab:green", "PRUNED": "tab:orange", "FAIL": "tab:red"}
    fig, ax = agg_figure((9, 3.5))
    starts = [t.datetime_start for t in trials if t.datetime_start]
    t0 = min(starts) if starts else None
    for t in trials:
        if "population_slot" not in t.user_attrs or t.datetime_start is None:
            continue
        end = t.datetime_complete or t.datetime_start
        left = (t.datetime_start - t0).total_seconds() / 60
        width = max((end - t.datetime_start).total_seconds() / 60, 1e-3)
        slot = int(t.user_attrs["population_slot"]) + 0.1 * int(
            t.user_attrs.get("worker_pid", 0) % 7
        )
        ax.barh(slot, width, left=left, color=colors.get(t.state.name, "tab:gray"), alpha=0.8)
        ax.text(left + width / 2, slot, str(t.number), ha="center", va="center", fontsize=7)
    for state, color in colors.items():
        ax.barh([], [], color=color, label=state.lower())
    ax.set(xlabel="minutes since the first trial", ylabel="population slot",
           title="trials per slot over time: pruned, completed, failed")  # fmt: skip
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _savefig(fig, path)


def pbt_figures(study, trials, out: Path, study_name: str) -> list[str]:
    """PBT: each hyperparameter's schedule per member, the lineage and the members' evals."""
    members = sorted((t for t in trials if "schedule" in t.user_attrs),
                     key=lambda t: t.user_attrs.get("pbt_member", t.number))  # fmt: skip
    keys = [k for k in members[0].user_attrs["schedule"][0] if k != "step"]
    fig, axes = agg_figure((4.5 * len(keys), 3.5), 1, len(keys), squeeze=False)
    for ax, key in zip(axes[0], keys, strict=True):
        for t in members:
            schedule = t.user_attrs["schedule"]
            end = max([*t.intermediate_values, *(row["step"] for row in schedule)], default=0)
            steps = [row["step"] for row in schedule] + [end]
            values = [float(row[key]) for row in schedule]
            values.append(values[-1])  # held to the end of the run
            ax.step(steps, values, where="post", label=f"m{t.user_attrs.get('pbt_member')}")
        ax.set(xlabel="agent step", ylabel=key, title=f"{key} schedule")
        if "lr" in key:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    lines = [
        f"![pbt schedules]({_savefig(fig, out / f'study_{study_name}_pbt_schedules.png').name})",
        "",
    ]
    curves = {}
    run_ids = [t.user_attrs.get("mlflow_run_id") for t in members]
    if all(run_ids):
        history = analysis.load_histories(run_ids, keys=(analysis.EVAL,))
        for t, run_id in zip(members, run_ids, strict=True):
            h = history[history["run_id"] == run_id].sort_values("step")
            curves[f"m{t.user_attrs.get('pbt_member')}"] = (h["step"].tolist(), h["value"].tolist())
    lineage = study.user_attrs.get("pbt_lineage", [])
    path = lineage_png(curves, lineage, len(members), out / f"study_{study_name}_pbt_lineage.png")
    lines += [f"![pbt lineage]({path.name})", ""]
    return lines


def cmd_report(args: list[str], command_line: str = "tatd3 report") -> int:
    """tatd3 report [out=reports experiment= study= group_by=agent.n_actors storage= env=]"""
    from tatd3.command import check_writable, parse_kv
    from tatd3.masking import mask_uri
    from tatd3.sweep.study import DEFAULT_STORAGE

    if any(a in ("-h", "--help") for a in args):
        print(cmd_report.__doc__)
        return 0
    opts = parse_kv(args, REPORT_KEYS, "report")
    import matplotlib

    matplotlib.use("Agg")  # the command, headless: Optuna's pyplot figures never open a window
    final = Path(opts["out"])
    if final.exists() and not final.is_dir():
        raise UserError(f"out={opts['out']!r} is a file; allowed: a folder for the report")
    check_writable("out", opts["out"], final / "report.md")
    uri = analysis.tracking_uri()
    # Built in a temporary folder beside ``out`` and moved into place whole: a report that
    # fails halfway leaves no half-written folder (and an older report stays as it was).
    final.parent.mkdir(parents=True, exist_ok=True)
    out = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
    try:
        sections = run_figures_or_error(out, opts)
        if opts["study"]:
            sections += study_figures(out, opts["study"], opts["storage"] or DEFAULT_STORAGE)
        from tatd3.checkpoint import atomic_write_text

        text = "\n".join(["# tatd3 report", "", f"Store: `{mask_uri(uri)}`", "", *sections])
        atomic_write_text(out / "report.md", text + "\n")
        if final.exists():
            shutil.rmtree(final)
        out.rename(final)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    pngs = sorted(p.name for p in final.glob("*.png"))
    print(f"report: {final / 'report.md'} with {len(pngs)} figures: {', '.join(pngs)}")
    return 0


def run_figures_or_error(out: Path, opts: dict) -> list[str]:
    """Make the output folder only once the store has been read successfully."""
    try:
        analysis.load_runs(experiment=opts["experiment"] or None)  # fails early, writes nothing
    except UserError:
        if not opts["study"]:
            raise
        # A store with sweep trials only: the study's figures are the report.
        from tatd3.sweep.study import DEFAULT_STORAGE, load_study

        load_study(opts["storage"] or DEFAULT_STORAGE, opts["study"])  # or its one-line error
        out.mkdir(parents=True, exist_ok=True)
        return []
    out.mkdir(parents=True, exist_ok=True)
    return run_figures(out, opts["experiment"], opts["group_by"], opts["env"])
