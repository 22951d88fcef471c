"""Does ``agent.precision=bf16`` learn as well as fp32? Eval curves of paired runs, same seeds.

    MLFLOW_TRACKING_URI=sqlite:///mlflow.db python experiments/bf16_check.py \\
        --experiment paper --pair pendulum_fp32 pendulum_bf16 \\
        --pair paper_normal_long paper_normal_long_bf16 --out experiments/results/bf16_learning.png

Each ``--pair`` is two ``group`` tags (fp32 first). Runs are matched by seed; one panel per
pair shows every run's deterministic evaluation curve (x: env frames), and the table printed
gives each run's evaluations at the frames both runs of a seed reached.

Result: experiments/results/bf16_learning.png: bf16 learns about as well as fp32 on
Pendulum (2 seeds) and on one walker seed (paper_normal_long: mean of its 30 evaluations
243.8 against 233.7; docs/benchmarks.md, "bf16 learning").
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from tatd3.analysis import EVAL, load_histories, load_runs  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", default=None)
    parser.add_argument("--pair", nargs=2, action="append", required=True, metavar="GROUP")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    fig, axes = plt.subplots(1, len(args.pair), figsize=(6.5 * len(args.pair), 4.2), squeeze=False)
    for ax, groups in zip(axes[0], args.pair, strict=True):
        print(f"## {groups[0]} against {groups[1]}")
        by_seed: dict[str, dict[str, object]] = {}
        for style, group in zip(("-", "--"), groups, strict=True):
            runs = load_runs(experiment=args.experiment, group=group)
            if runs.empty:
                raise SystemExit(f"no run has group={group!r}")
            hist = load_histories(runs["run_id"], keys=[EVAL])
            for _, run in runs.iterrows():
                seed = run["params.train.seed"]
                curve = hist[hist["run_id"] == run["run_id"]].sort_values("step")
                label = f"{run['params.agent.precision']} seed {seed} ({run['status']})"
                ax.plot(curve["step"], curve["value"], style, label=label)
                by_seed.setdefault(seed, {})[group] = curve.set_index("step")["value"]
        for seed, pair in sorted(by_seed.items()):
            if len(pair) < 2:
                continue
            a, b = (pair[g] for g in groups)
            n = min(len(a), len(b))
            print(f"seed {seed}: first {n} evaluations (frames {a.index[0]:,}..{a.index[n - 1]:,})")
            print(f"  fp32: {', '.join(f'{v:.0f}' for v in a.iloc[:n])}")
            print(f"  bf16: {', '.join(f'{v:.0f}' for v in b.iloc[:n])}")
            print(
                f"  mean of those evaluations: fp32 {a.iloc[:n].mean():.1f}, "
                f"bf16 {b.iloc[:n].mean():.1f}"
            )
        ax.set_title(f"{groups[0]} vs {groups[1]}")
        ax.set_xlabel("env frames")
        ax.set_ylabel("deterministic eval return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(args.out)


if __name__ == "__main__":
    main()
