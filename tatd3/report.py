"""``tatd3 report``: the notebooks' figures and tables as PNGs and a ``report.md``."""

from __future__ import annotations

from pathlib import Path

from tatd3 import analysis
from tatd3.errors import UserError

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
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def run_figures(out: Path, experiment: str, group_by: str, env: str) -> list[str]:
    """Learning curves by group, and the summary table, for the tracked training runs."""
    import matplotlib.pyplot as plt

    params = {"env.id": env} if env else None
    runs = analysis.load_runs(experiment=experiment or None, params=params)
    history = analysis.load_histories(runs["run_id"])
    lines = [f"## Runs grouped by `{group_by}`", ""]
    for key, name, label in (
        (analysis.EVAL, "eval_curves.png", "deterministic evaluation return"),
        (analysis.EPISODE, "train_curves.png", "training episode return"),
    ):
        if not (history["key"] == key).any():
            continue
        table = analysis.curves(runs, history, key, group_by)
        fig, ax = plt.subplots(figsize=(8, 4.5))
        analysis.plot_curves(table, ax, title=f"{label}: mean and 95% bootstrap CI", ylabel=label)
        _savefig(fig, out / name)
        lines += [f"![{label}]({name})", ""]
    summary = analysis.summary_table(runs, history, group_by)
    lines += [analysis.markdown_table(summary), ""]
    summary.to_csv(out / "summary.csv", index=False)
    return lines


def study_figures(out: Path, study_name: str, storage: str) -> list[str]:
    """Optuna's figures for one study: history, importances, parallel coordinates, slices."""
    import matplotlib

    matplotlib.use("Agg")
    import optuna
    from optuna.visualization import matplotlib as ovm

    from tatd3.sweep.study import best_table, load_study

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
    rows = [
        {
            "trial": r["trial"],
            "value": r["value"],
            "state": r["state"],
            **{k: str(v) for k, v in r["params"].items()},
        }
        for r in best_table(study, 10)
    ]
    import pandas as pd

    lines += ["Top trials:", "", analysis.markdown_table(pd.DataFrame(rows), digits=4), ""]
    return lines


def cmd_report(args: list[str]) -> int:
    """tatd3 report [out=reports experiment= study= group_by=agent.n_actors storage= env=]"""
    from tatd3.command import parse_kv
    from tatd3.sweep.study import DEFAULT_STORAGE

    if any(a in ("-h", "--help") for a in args):
        print(cmd_report.__doc__)
        return 0
    opts = parse_kv(args, REPORT_KEYS, "report")
    out = Path(opts["out"])
    uri = analysis.tracking_uri()
    sections = run_figures_or_error(out, opts)
    if opts["study"]:
        sections += study_figures(out, opts["study"], opts["storage"] or DEFAULT_STORAGE)
    from tatd3.masking import mask_uri

    text = "\n".join(["# tatd3 report", "", f"Store: `{mask_uri(uri)}`", "", *sections])
    (out / "report.md").write_text(text + "\n")
    pngs = sorted(p.name for p in out.glob("*.png"))
    print(f"report: {out / 'report.md'} with {len(pngs)} figures: {', '.join(pngs)}")
    return 0


def run_figures_or_error(out: Path, opts: dict) -> list[str]:
    """Make the output folder only once the store has been read successfully."""
    analysis.load_runs(experiment=opts["experiment"] or None)  # fails early, writes nothing
    out.mkdir(parents=True, exist_ok=True)
    return run_figures(out, opts["experiment"], opts["group_by"], opts["env"])
