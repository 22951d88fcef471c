"""PBT against a static config at the same total frames: a table and a figure.

    python experiments/pbt_vs_static.py \\
        --pbt runs/study/runs/sweeps/pbt_future_work/pbt \\
        --static runs/study/runs/sweeps/future_work/validate-<id> \\
        --out experiments/results/pbt_vs_static

``--pbt`` is a PBT sweep's member dir (``m0``, ``m1``, ... with ``summary.json``; the
``lineage.csv`` beside them says who copied whom). ``--static`` is a validation dir
(``tatd3 best validate=true``: its rank-1 trial's seeds, or ``--static-trial N``), the
published results (``experiments/results``: ``future_work/validation.csv`` ranks the trials,
whose runs are ``future_work_validate_t<trial>_s<seed>``; ``--study`` names another), or any
dir whose sub-dirs are finished runs. Both sides are read from their ``summary.json`` files,
so every number is the deterministic evaluation that training logged.

``--unfinished`` compares a PBT that is still training, from the ``progress.json`` of a
snapshot of its last checkpoint (``tatd3 publish run`` writes one per member
into ``experiments/results/in_progress/``; ``--members 'pbt_future_work_s*'`` picks them):
its members as far as they got, against the static runs cut at the same agent steps per run.

    python experiments/pbt_vs_static.py --unfinished \
        --pbt experiments/results/in_progress --members 'pbt_future_work_s*' \
        --static experiments/results --out experiments/results/in_progress/pbt_vs_static

The comparison is at the same *total* env frames: PBT's 8 members together against the
static config's 5 seeds together (``sweeps/pbt_future_work.yaml`` gives each member 5/8 of
a static run's frames). A line on stderr says so when the totals differ by more than 5%.
The static runs are also cut at PBT's agent steps per run (each run's evaluations up to
then, its last one as "final"), for the same updates and about the same frames per run;
and at PBT's total shared by the static runs (8 members' frames over 5 seeds), for the
same total where the budgets differ.

Writes into ``--out``:

- ``table.csv``: per group (PBT, PBT's best member by its final evaluation, static, static
  cut at PBT's agent steps per run, static cut at PBT's total frames over its runs): runs,
  env frames per run and in all, final evaluation (median, IQM, min), best evaluation
  (median), runs whose evaluation reached 300 and the median env frames to the first such
  evaluation (over every run, one that never got there counting as never);
- ``table.md``: the same as a markdown table;
- ``curves.png``: evaluation return against env frames, each run thin, the median bold;
- ``sources.json``: the dirs and runs that were read, and this command.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from tatd3.analysis import cut_evals, eval_group_row  # noqa: E402
from tatd3.checkpoint import atomic_write_text, write_json  # noqa: E402
from tatd3.run import SOLVED_THRESHOLD  # noqa: E402

SUMMARY, PROGRESS = "summary.json", "progress.json"


def finished_runs(root: Path, members: str = "*", unfinished: bool = False) -> list[Path]:
    """Sub-dirs of ``root`` named like ``members`` that hold a finished run (``summary.json``),
    or with ``unfinished`` also a snapshot of an unfinished one (``progress.json``), sorted."""
    names = (SUMMARY, PROGRESS) if unfinished else (SUMMARY,)
    return sorted(
        p for p in root.glob(members) if p.is_dir() and any((p / n).is_file() for n in names)
    )


def load_run(run: Path) -> dict:
    """A run's ``summary.json``, else (an unfinished run's snapshot) its ``progress.json``."""
    path = run / SUMMARY if (run / SUMMARY).is_file() else run / PROGRESS
    return json.loads(path.read_text())


def static_runs(root: Path, trial: int | None, study: str) -> tuple[list[Path], str]:
    """The runs of the static side: a validation's chosen trial (from a validation dir, or
    the published results: the table in ``<study>/``, each run ``<study>_validate_t<N>_s<seed>``),
    else every finished run."""
    published = not (root / "validation.csv").is_file()
    table = root / study / "validation.csv" if published else root / "validation.csv"
    if not table.is_file():
        return finished_runs(root), "static"
    ranked = pd.read_csv(table)
    if trial is None:
        trial = int(ranked.sort_values("rank")["trial"].iloc[0])
    elif trial not in set(ranked["trial"]):
        raise SystemExit(
            f"pbt_vs_static: --static-trial {trial} is not in {table}; "
            f"allowed: {', '.join(map(str, ranked['trial']))}"
        )
    glob = f"{study}_validate_t{trial}_s*" if published else f"trial_{trial:04d}_*"
    return finished_runs(root, glob), f"static: trial {trial}"


def evals_of(summary: dict) -> list[tuple[float, float]]:
    return [(e["env_step"], e["mean"]) for e in summary["evals"]]


def row(
    name: str, summaries: list[dict], frames: int | None = None, steps: int | None = None
) -> dict:
    """One group's row; ``frames`` or ``steps`` (agent steps: as many updates): as if its
    runs had stopped there (their evaluations up to then, the last of them as the final one)."""
    runs = [evals_of(s) for s in summaries]
    per_run = [s["env_steps"] for s in summaries]
    if steps is not None:
        kept = [[e for e in s["evals"] if e["step"] <= steps] for s in summaries]
        if not all(kept):
            raise SystemExit(f"pbt_vs_static: a static run has no evaluation by step {steps}")
        runs = [evals_of({"evals": k}) for k in kept]
        per_run = [k[-1]["env_step"] for k in kept]
    elif frames is not None:
        runs = [cut_evals(r, frames) for r in runs]
        if not all(runs):
            raise SystemExit(f"pbt_vs_static: a static run has no evaluation by {frames} frames")
        per_run = [min(n, frames) for n in per_run]
    return eval_group_row(name, runs, per_run)


def markdown(rows: list[dict]) -> str:
    """``table.csv``'s rows as a markdown table (for a README or a snapshot's table.md)."""
    head = ("group", "runs", "env frames per run", "final eval: median", "IQM", "min",
            "best eval: median", "runs reaching 300", "frames to eval 300: median")  # fmt: skip

    def num(v) -> str:
        return "not reached" if pd.isna(v) else f"{v:,.0f}" if v >= 1000 else f"{v:.1f}"

    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["group"], str(r["runs"]), f"{r['env_frames_per_run']:,}"]
        cells += [f"{r[k]:.1f}" for k in ("final_eval_median", "final_eval_iqm", "final_eval_min",
                                          "best_eval_median")]  # fmt: skip
        cells += [str(r["runs_reaching_300"]), num(r["frames_to_eval_300_median"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def draw(groups: dict[str, list[dict]], path: Path, per_run: int, level: int) -> None:
    fig, ax = plt.subplots(figsize=(8, 4.8))
    for (name, summaries), color in zip(groups.items(), ["tab:orange", "tab:blue"], strict=False):
        # The median where every run has evaluations on both sides (runs' evaluation frames
        # differ a little): beyond a run's last one it would be the median of fewer runs.
        lo = max(s["evals"][0]["env_step"] for s in summaries)
        hi = min(s["evals"][-1]["env_step"] for s in summaries)
        grid = sorted({e["env_step"] for s in summaries for e in s["evals"]} | {lo, hi})
        grid = [g for g in grid if lo <= g <= hi]
        curves = []
        for s in summaries:
            x = [e["env_step"] for e in s["evals"]]
            y = [e["mean"] for e in s["evals"]]
            ax.plot(x, y, color=color, alpha=0.25, linewidth=0.8)
            curves.append(np.interp(grid, x, y, right=np.nan))
        ax.plot(grid, np.nanmedian(np.array(curves), axis=0), color=color, linewidth=2.2,
                label=f"{name} (median of {len(summaries)})")  # fmt: skip
    ax.axhline(SOLVED_THRESHOLD, color="grey", linestyle=":", linewidth=1)
    ax.axvline(per_run, color="grey", linestyle="--", linewidth=1,
               label=f"PBT's frames per run ({per_run:,})")  # fmt: skip
    if level > per_run:
        ax.axvline(level, color="grey", linestyle="-.", linewidth=1,
                   label=f"PBT's total over the static runs ({level:,} each)")  # fmt: skip
    ax.set_xlabel("env frames")
    ax.set_ylabel("deterministic evaluation return")
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pbt", type=Path, required=True, help="the PBT sweep's pbt/ dir")
    parser.add_argument("--static", type=Path, required=True, help="a validation dir or runs")
    parser.add_argument("--static-trial", type=int, help="the validation's trial (rank 1)")
    parser.add_argument("--study", default="future_work", help="the published validation's")
    parser.add_argument("--members", default="*", help="the PBT dir's members (a glob)")
    parser.add_argument(
        "--unfinished", action="store_true", help="PBT members may be snapshots (progress.json)"
    )
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    for flag, root in (("--pbt", args.pbt), ("--static", args.static)):
        if not root.is_dir():
            print(f"pbt_vs_static: {flag} {root} is not a directory", file=sys.stderr)
            return 2
    pbt = finished_runs(args.pbt, args.members, args.unfinished)
    static, static_name = static_runs(args.static, args.static_trial, args.study)
    for flag, runs, root in (("--pbt", pbt, args.pbt), ("--static", static, args.static)):
        if not runs:
            what = "run (summary.json or progress.json)" if flag == "--pbt" and args.unfinished \
                else "finished run (summary.json)"  # fmt: skip
            print(f"pbt_vs_static: {flag} {root} holds no {what}", file=sys.stderr)
            return 2
    load = [load_run(p) for p in pbt]
    keep = [load_run(p) for p in static]
    best = max(range(len(load)), key=lambda i: load[i]["final_eval_mean"])
    per_run = int(np.median([s["env_steps"] for s in load]))
    steps = int(np.median([s["evals"][-1]["step"] for s in load]))
    pbt_name = "pbt"
    if any(s.get("finished") is False for s in load):
        # Still training: its total cannot match yet; the static runs cut at its agent steps
        # per run are the comparison that holds.
        pbt_name = f"pbt, unfinished ({per_run:,} frames per run so far)"
        print(f"pbt_vs_static: PBT is unfinished: {per_run:,} env frames per run so far; "
              "compare it with the static runs cut there", file=sys.stderr)  # fmt: skip
    else:
        totals = [sum(s["env_steps"] for s in side) for side in (load, keep)]
        if abs(totals[0] - totals[1]) > 0.05 * totals[1]:
            print(f"pbt_vs_static: PBT's runs have {totals[0]:,} env frames in all and the "
                  f"static ones {totals[1]:,}: not the same total", file=sys.stderr)  # fmt: skip
    rows = [
        row(pbt_name, load),
        row(f"pbt: best member ({pbt[best].name})", [load[best]]),
        row(static_name, keep),
        # At the members' agent steps (as many updates per run; frames differ by a few, so a
        # cut at PBT's median frames could drop an evaluation at the same step).
        row(f"{static_name}, cut at pbt's agent steps per run", keep, steps=steps),
    ]
    # And at PBT's total: the static runs, together, as many frames as the members (the
    # static row itself where the totals match; less where PBT is unfinished or cut short).
    level = sum(s["env_steps"] for s in load) // len(keep)
    rows.append(row(f"{static_name}, cut at pbt's total frames", keep, level))
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "table.csv", pd.DataFrame(rows).to_csv(index=False))
    atomic_write_text(args.out / "table.md", markdown(rows))
    draw({pbt_name: load, static_name: keep}, args.out / "curves.png", per_run, level)
    write_json(
        args.out / "sources.json",
        {
            "command": " ".join(["python experiments/pbt_vs_static.py", *(argv or sys.argv[1:])]),
            "pbt": [str(p) for p in pbt],
            "static": [str(p) for p in static],
        },
    )
    print(pd.DataFrame(rows).to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
