"""Tables and figures of what is published in ``experiments/results/``, and a validation
brought back into a new checkout from its published runs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import yaml

from tatd3.analysis import MILESTONES
from tatd3.checkpoint import write_json
from tatd3.publish.runs import EVAL_BEST, PublishError
from tatd3.publish.store import group_of
from tatd3.run import CONFIG, SOLVED_THRESHOLD, SUMMARY
from tatd3.run import VALIDATION_PLAN as PLAN
from tatd3.run import VALIDATION_TESTS as TESTS


def _fmt(values: list, digits: int = 0, unit: str = "") -> str:
    got = [v for v in values if v is not None]
    if not got:
        return "not reached"
    text = " / ".join(f"{v:,.{digits}f}{unit}" for v in got)
    missed = len(values) - len(got)
    return text + (f" ({missed} not reached)" if missed else "")


def _eval_episodes(folder: Path, summary: dict) -> int:
    if (folder / CONFIG).is_file():
        return int(yaml.safe_load((folder / CONFIG).read_text())["train"]["eval_episodes"])
    return int(summary.get("eval_episodes", 10))


def table(out_root: Path) -> str:
    """Markdown rows, one per group of published runs (name without ``_s<seed>``)."""
    groups: dict[str, list[Path]] = {}
    for summary in sorted(out_root.glob("*/summary.json")):
        group = group_of(summary.parent.name)
        groups.setdefault(group, []).append(summary.parent)
    lines = [
        "| runs | seeds | episodes to 100-ep training mean 300 | env frames to it "
        "| first eval ≥ 300 at (frames) | eval episodes | final policy, 100-ep eval "
        "| policy.pt, 100-ep eval | frames used | wall time |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    for group, dirs in groups.items():
        s = [json.loads((d / "summary.json").read_text()) for d in dirs]
        finals = [json.loads((d / "eval_final.json").read_text())["mean"] for d in dirs]
        bests = [
            json.loads((d / "eval.json").read_text())["mean"]
            for d in dirs
            if (d / "eval.json").exists()
        ]
        # The periodic evals' episodes: train.eval_episodes in config.yaml, or an SB3 run's
        # summary key (10 where neither says, as SB3 runs before it was recorded).
        protocols = [_eval_episodes(d, x) for d, x in zip(dirs, s, strict=True)]
        first_300 = []
        for d in dirs:
            evals = pd.read_csv(d / "evals.csv")
            hits = evals.loc[evals["mean"] >= SOLVED_THRESHOLD, "env_step"]
            first_300.append(int(hits.iloc[0]) if len(hits) else None)
        lines.append(
            f"| {group} | {len(dirs)} | {_fmt([x['episodes_to_300'] for x in s])} "
            f"| {_fmt([x.get('env_steps_to_300') for x in s])} "
            f"| {_fmt(first_300)} | {' / '.join(sorted(set(map(str, protocols))))} "
            f"| {_fmt(finals, 1)} | {_fmt(bests, 1) if bests else '—'} "
            f"| {_fmt([x['env_steps'] for x in s])} "
            f"| {_fmt([x['wall_s'] / 60 for x in s], 1, ' min')} |"
        )
    return "\n".join(lines)


def published_name(plan_name: str) -> str:
    """What a validation run (``future_work/validate-t57-s1000`` in its plan) is published as:
    ``future_work_validate_t57_s1000``. The one place that says so: the pipeline asks
    ``publish.py validation-runs`` too."""
    return plan_name.replace("/", "_").replace("-", "_")


def validation_runs(where: Path) -> list[tuple[Path, str]]:
    """Each run dir of the validation dir ``where`` that exists, with its published name (from
    the plan's run names, as ``restore_validation`` finds them again)."""
    plan = json.loads((where / PLAN).read_text())
    pairs = zip(plan["dirs"], plan["names"], strict=True)
    return [(where / run, published_name(name)) for run, name in pairs if (where / run).is_dir()]


def restore_validation(plan_path: Path, dest: Path, published: Path) -> list[str]:
    """A new checkout's validation dir from a validation's committed ``validation_plan.json``
    and its runs published so far: each finished run gets back its ``summary.json`` and
    ``validation_test.json``, all that ``tatd3 best validate=true resume=<dest>`` needs of a
    finished run to rank it, and it trains the rest. Returns the names restored."""
    if (dest / PLAN).exists():
        raise PublishError(f"{dest} already holds a validation; give a new dir")
    plan = json.loads(plan_path.read_text())
    dest.mkdir(parents=True)
    restored = []
    for run, name in zip(plan["dirs"], plan["names"], strict=True):
        folder = published / published_name(name)
        if (folder / SUMMARY).is_file() and (folder / TESTS).is_file():
            (dest / run).mkdir()
            for part in (SUMMARY, TESTS):
                shutil.copy2(folder / part, dest / run / part)
            restored.append(published_name(name))
    shutil.copy2(plan_path, dest / PLAN)  # last: a dir with its plan is a whole one
    return restored


SNAPSHOT = "snapshot.json"  # when, and on which CPU, a run's progress.json was taken


def merge_progress(new_root: Path, old_root: Path, published: Path, at: str, cpu: str) -> list:
    """Make ``new_root`` (a snapshot of the unfinished runs just taken) hold, per run name, the
    further of it and the last snapshot ``old_root``: a checkout that lost ``runs/`` starts its
    runs again, and its first snapshots must not replace further ones. A run of the last
    snapshot that this one lacks is kept; one published as finished (``published/<name>/``
    has its summary) is left out. The runs taken now get ``snapshot.json`` (``at``, ``cpu``).
    Returns one line per run kept from ``old_root``."""
    for path in new_root.glob("*/progress.json"):
        if not (path.parent / SNAPSHOT).exists():
            write_json(path.parent / SNAPSHOT, {"at": at, "cpu": cpu})
    kept = []
    for path in sorted(old_root.glob("*/progress.json")) if old_root.is_dir() else []:
        name = path.parent.name
        if (published / name / SUMMARY).is_file():
            continue
        old_steps = json.loads(path.read_text())["total_steps"]
        now = new_root / name / "progress.json"
        if now.is_file():
            new_steps = json.loads(now.read_text())["total_steps"]
            if new_steps >= old_steps:
                continue
            shutil.rmtree(now.parent)
            why = f"further than this snapshot's {new_steps:,}"
        else:
            why = "not in this snapshot"
        shutil.copytree(path.parent, new_root / name)
        kept.append(f"{name}: the last snapshot's {old_steps:,} steps kept ({why})")
    return kept


def progress_table(out_root: Path) -> str:
    """Markdown rows, one per unfinished published run (its ``progress.json``): where it
    stands at its last checkpoint, and when and where that was (its ``snapshot.json``)."""
    lines = [
        "| run | env | agent steps done / budget | episodes | 100-ep training mean "
        "| positive episodes of the last 100 | last eval (episodes) | best eval "
        "| best.pt, test (episodes) | wall time | snapshot |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for path in sorted(out_root.glob("*/progress.json")):
        p = json.loads(path.read_text())
        stamp = path.parent / SNAPSHOT
        taken = "—"
        if stamp.is_file():
            s = json.loads(stamp.read_text())
            taken = f"{s['at']}, {s['cpu']}"
        config = yaml.safe_load((path.parent / CONFIG).read_text())
        train = config.get("train", {})
        budget = f"{p['total_steps']:,} / {train.get('total_steps', 0):,}"
        if train.get("max_episodes"):
            budget += f" (or {train['max_episodes']} episodes)"
        last = "—"
        if p["evals"]:
            e = p["evals"][-1]
            last = f"{e['mean']:.1f} at {e['env_step']:,} frames ({train.get('eval_episodes')})"
        best = "—" if p["best_eval_mean"] is None else f"{p['best_eval_mean']:.1f}"  # no eval yet
        tested = "—"
        if (path.parent / EVAL_BEST).is_file():
            t = json.loads((path.parent / EVAL_BEST).read_text())
            tested = f"{t['mean']:.1f} ± {t['std']:.1f}, step {t['step']:,} ({t['episodes']})"
        lines.append(
            f"| {path.parent.name} | {p['env_id']} | {budget} | {p['episodes']} "
            f"| {p['return_mean100']:.1f} | {p['positive_episodes_last100']} | {last} "
            f"| {best} | {tested} | {p['wall_s'] / 3600:.1f} h | {taken} |"
        )
    return "\n".join(lines)


def validation_table(csv: Path) -> str:
    """Markdown rows of a ``tatd3 best validate=true`` table (``validation.csv``), one per
    config: its values, the validation score and its value per seed, against a control (where
    the validation had one) the paired difference, both policies' 100-episode test medians and
    IQMs, and per seed the episode of a 100-episode training mean of 300 and the frames to the
    first periodic eval of 300 ("—": never)."""
    frame = pd.read_csv(csv, dtype=str)
    keys = [c for c in frame.columns if c.startswith(("agent.", "train.", "env."))]
    paired = bool("diff_mean" in frame.columns and frame["diff_mean"].notna().any())

    columns = [
        "rank", "trial", *(f"`{k}`" for k in keys), "validation score (95% CI)", "per seed",
        *(["against the control: paired difference (95% CI), p, seeds better"] * paired),
        "`best.pt` test, median / IQM", "final policy test, median / IQM", "seeds",
        "episodes to a training mean of 300", "frames to the first eval ≥ 300 (median)",
    ]  # fmt: skip
    lines = ["| " + " | ".join(columns) + " |", "|---" * len(columns) + "|"]
    for _, r in frame.iterrows():
        cells = [
            "control" if _missing(r["rank"]) else str(int(float(r["rank"]))),
            r["trial"] if _missing(r.get("control")) else f"{r['trial']}: {r['control']}",
            *(_param(r[k]) for k in keys),
            f"{_num(r['validate_mean'])} ({_num(r['ci_low'])} to {_num(r['ci_high'])})",
            _per_seed(r.get("validate_values"), 1),
            *([_against(r)] if paired else []),
            f"{_num(r['test_median'])} / {_num(r['test_iqm'])}",
            f"{_num(r.get('test_final_median'))} / {_num(r.get('test_final_iqm'))}",
            r["seeds"].replace(" ", " / "),
            _per_seed(r["episodes_to_300"]),
            f"{_per_seed(r['frames_to_eval_300'])} ({_num(r['frames_to_eval_300_median'], 0)})",
        ]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def _missing(value) -> bool:
    return value is None or pd.isna(value) or value in ("None", "nan", "")


def _num(value: str | None, digits: int = 1) -> str:
    return "—" if _missing(value) else f"{float(value):,.{digits}f}"


def _param(value: str | None) -> str:
    if _missing(value):
        return "—"  # the control's row: its values are its experiment's
    try:
        number = float(value)
    except ValueError:
        return value  # a categorical choice
    return str(int(number)) if number.is_integer() else f"{number:.3g}"


def _per_seed(cell: str | None, digits: int = 0) -> str:
    cells = [] if _missing(cell) else str(cell).split()
    return " / ".join(_num(v, digits) for v in cells) or "—"


def _against(r) -> str:
    if _missing(r["diff_mean"]):
        return "—"
    return (
        f"{float(r['diff_mean']):+.1f} ({_num(r['diff_ci_low'])} to {_num(r['diff_ci_high'])}),"
        f" p = {float(r['p_value']):.2g}, {int(float(r['seeds_better']))} of "
        f"{len(str(r['seeds']).split())}"
    )


def figures(out_root: Path, groups: list[str], name: str = "learning_curves.png") -> list[Path]:
    """Every published run of ``groups``: eval vs env frames, training mean vs episode, drawn
    into ``out_root/name``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, (ax_eval, ax_train) = plt.subplots(1, 2, figsize=(13, 4.8))
    env_id = "BipedalWalker-v3"  # a run folder with no config.yaml: the paper's normal walker
    for color, group in zip(colors, groups):
        dirs = sorted(d for d in out_root.glob(f"{group}_s*") if (d / "episodes.csv").is_file())
        if dirs and (dirs[0] / CONFIG).is_file():
            env_id = yaml.safe_load((dirs[0] / CONFIG).read_text())["env"]["id"]
        for i, run in enumerate(dirs):
            label = f"{group} ({len(dirs)} seeds)" if i == 0 else None
            evals = pd.read_csv(run / "evals.csv")
            ax_eval.plot(evals["env_step"], evals["mean"], "o-", ms=3, lw=1.2, color=color,
                         alpha=0.8, label=label)  # fmt: skip
            episodes = pd.read_csv(run / "episodes.csv")
            ax_train.plot(episodes["episode"], episodes["mean100"], lw=1.5, color=color,
                          alpha=0.8, label=label)  # fmt: skip
    ax_eval.set(xlabel="environment frames", ylabel="deterministic eval return (10–20 episodes)")
    ax_train.set(xlabel="episode", ylabel="100-episode mean training return")
    m = MILESTONES.get(env_id, MILESTONES["BipedalWalker-v3"])
    ax_train.axvline(m["episode"], color="tab:red", ls=":", lw=1, label=f"paper: {m['claim']}")
    ax_train.axhline(m["score"], color="tab:red", ls=":", lw=1)
    ax_eval.axhline(m["reference"], color="tab:green", ls="--", lw=1, label=m["reference_label"])
    for ax in (ax_eval, ax_train):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"{env_id} on a 2-core CPU: each line is one seed")
    fig.tight_layout()
    path = out_root / name
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return [path]
