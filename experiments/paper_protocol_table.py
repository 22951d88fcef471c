"""A study on the paper's protocol, seed by seed: the table and the figure its README rows use.

    python experiments/paper_protocol_table.py \\
        --storage sqlite:///experiments/results/paper_protocol/optuna.db \\
        --tracking sqlite:///experiments/results/paper_protocol/mlflow.db \\
        --out experiments/results/paper_protocol

Reads each trial's state and params from the Optuna storage, and each seed's training
returns and evaluations from its MLflow run (``study=<study>``, tags ``trial`` and
``trial_seed``), so it runs on a clone from the published stores. Writes into ``--out``:

- ``seeds.csv``: per seed run: trial, state, seed, episodes, the 100-episode training mean
  at episode 300 (the seed paper's measure; empty for a seed stopped before it), env frames
  at episode 300, the first evaluation of 300 or more (env frames; empty if none), the best
  and last evaluation, and the trial's params;
- ``table.md``: per trial, best first: its params in short, each seed's training mean at
  episode 300 and their mean, and how it stands against the enqueued control (trial 0);
- ``curves.png``: each seed's 100-episode training mean against episodes, the control bold.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import optuna  # noqa: E402
import pandas as pd  # noqa: E402
from mlflow.tracking import MlflowClient  # noqa: E402

EPISODE, WINDOW, SOLVED = 300, 100, 300.0
SHORT = {"agent.actor_lr": "actor lr", "agent.critic_lr": "critic lr", "agent.batch_size": "batch",
         "agent.noise_schedule": "noise", "agent.exploration_noise": "from",
         "agent.exploration_noise_final": "to", "agent.noise_decay_steps": "over",
         "train.learning_starts": "random steps", "env.fall_penalty": "fall"}  # fmt: skip


def history(client: MlflowClient, run_id: str, key: str) -> list[tuple[int, float]]:
    return sorted((m.step, m.value) for m in client.get_metric_history(run_id, key))


def seed_row(client: MlflowClient, run, trial: optuna.trial.FrozenTrial) -> dict:
    episodes = history(client, run.info.run_id, "train/episode_return")
    evals = history(client, run.info.run_id, "eval/mean")
    returns = [v for _, v in episodes]
    reached = len(returns) >= EPISODE
    first = next((f for f, v in evals if v >= SOLVED), None)
    return {
        "trial": trial.number,
        "state": trial.state.name,
        "seed": int(run.data.tags["trial_seed"]),
        "episodes": len(returns),
        "train_mean_at_300": float(np.mean(returns[EPISODE - WINDOW : EPISODE]))
        if reached
        else None,
        "frames_at_300": episodes[EPISODE - 1][0] if reached else None,
        "first_eval_300_frames": first,
        "best_eval": max((v for _, v in evals), default=None),
        "last_eval": evals[-1][1] if evals else None,
        **{f"param.{k}": v for k, v in trial.params.items()},
        "returns": returns,
    }


def short_params(params: dict) -> str:
    def fmt(v):
        return f"{v:.1e}" if isinstance(v, float) and abs(v) < 0.01 else (
            f"{v:.2f}" if isinstance(v, float) else str(v))  # fmt: skip

    keys = [k for k in SHORT if k in params]
    if params.get("agent.noise_schedule") == "constant":  # the schedule's other keys are unused
        keys = [k for k in keys if k not in ("agent.exploration_noise_final",
                                             "agent.noise_decay_steps")]  # fmt: skip
    return ", ".join(f"{SHORT[k]} {fmt(params[k])}" for k in keys)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--storage", required=True)
    parser.add_argument("--tracking", required=True)
    parser.add_argument("--study", default="paper_protocol")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    study = optuna.load_study(study_name=args.study, storage=args.storage)
    trials = {t.number: t for t in study.get_trials(deepcopy=False)}
    client = MlflowClient(tracking_uri=args.tracking)
    exps = [e.experiment_id for e in client.search_experiments()]
    runs = client.search_runs(exps, f"tags.study = '{args.study}'", max_results=5000)
    rows = [seed_row(client, r, trials[int(r.data.tags["trial"])])
            for r in runs if "trial_seed" in r.data.tags]  # fmt: skip
    rows.sort(key=lambda r: (r["trial"], r["seed"]))
    args.out.mkdir(parents=True, exist_ok=True)
    frame = pd.DataFrame(rows)
    frame.drop(columns="returns").to_csv(args.out / "seeds.csv", index=False)

    control = 0  # the spec's control (or its first enqueued point)
    by_trial = frame.groupby("trial")
    table = []
    for number, seeds in by_trial:
        t = trials[number]
        means = seeds["train_mean_at_300"]
        table.append({"trial": number, "state": t.state.name, "value": t.value,
                      "seeds": " / ".join("—" if pd.isna(v) else f"{v:.1f}" for v in means),
                      "params": short_params(t.params)})  # fmt: skip
    table.sort(key=lambda r: (r["value"] is None, -(r["value"] or 0)))
    # A pruned trial's value is its training mean so far at the rung, not the objective:
    # only complete trials are set against a complete control.
    complete = trials[control].state == optuna.trial.TrialState.COMPLETE
    ctrl = trials[control].value if complete else None
    head = (f"| trial | state | {WINDOW}-ep training mean at episode {EPISODE}, per seed "
            f"| trial's value | against trial {control} | params |")  # fmt: skip
    lines = [head, "|---|---|---|---|---|---|"]
    for r in table:
        value = "—" if r["value"] is None else f"{r['value']:.1f}"
        if r["trial"] == control:
            versus = "(the control: TD3's defaults)"
        elif r["state"] != "COMPLETE" or ctrl is None:
            versus = "—"
        else:
            versus = f"{r['value'] - ctrl:+.1f}"
        lines.append(
            f"| {r['trial']} | {r['state']} | {r['seeds']} | {value} | {versus} | {r['params']} |"
        )
    if not complete:
        state = trials[control].state.name.lower()
        lines += ["", f"Trial {control}, the control, was {state} (its value is its training "
                  "mean so far): no trial is set against it."]  # fmt: skip
    (args.out / "table.md").write_text("\n".join(lines) + "\n")

    fig, ax = plt.subplots(figsize=(9, 5))
    colors = plt.get_cmap("tab10")
    for r in rows:
        returns = pd.Series(r["returns"])
        mean = returns.rolling(WINDOW, min_periods=1).mean()
        bold = r["trial"] == control
        first = r["seed"] == min(s["seed"] for s in rows if s["trial"] == r["trial"])
        label = f"trial {r['trial']}" + (" (control)" if bold else "") if first else None
        color = "black" if bold else colors(r["trial"] % 10)
        ax.plot(np.arange(1, len(mean) + 1), mean, color=color, label=label,
                linewidth=2.2 if bold else 1.0, alpha=1.0 if bold else 0.8)  # fmt: skip
    ax.axhline(SOLVED, color="grey", linestyle=":", linewidth=1)
    ax.axvline(EPISODE, color="grey", linestyle="--", linewidth=1)
    ax.set(xlabel="episode", ylabel=f"{WINDOW}-episode training mean (true returns)",
           title=f"study {args.study}: each seed, the control bold")  # fmt: skip
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(args.out / "curves.png", dpi=110)
    print((args.out / "table.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
