"""Learning-curve figure of one run (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tatd3.run import SOLVED_THRESHOLD, upgrade


def agg_figure(figsize: tuple[float, float], nrows: int = 1, ncols: int = 1, **kwargs):
    """A figure on its own Agg canvas and its axes (``Figure.subplots``), without pyplot.

    No backend is switched under a caller (a notebook keeps its inline one), no figure is left
    in pyplot's registry to close, and matplotlib.pyplot is never imported.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=100)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, **kwargs)


def lineage_png(curves: dict, lineage: list[dict], n_members: int, path: Path) -> Path:
    """PBT: each member's eval curve (``{label: (env frames, returns)}``) beside its lineage,
    an arrow at each copy's env frame from the parent to the member that took its weights."""
    fig, (ax_eval, ax_tree) = agg_figure((13, 4.5), 1, 2)
    for label, (frames, returns) in curves.items():
        ax_eval.plot(frames, returns, "-", label=label)
    ax_eval.set(xlabel="env frames", ylabel="deterministic eval return", title="PBT members")
    if curves:
        ax_eval.legend(fontsize=7)
    for row in lineage:
        ax_tree.annotate(
            "", xy=(row["env_step"], row["member"]), xytext=(row["env_step"], row["parent"]),
            arrowprops={"arrowstyle": "->", "color": "tab:blue", "alpha": 0.6},
        )  # fmt: skip
    ax_tree.set(xlabel="env frames", ylabel="member", title="lineage: parent -> member copies")
    ax_tree.set_ylim(-0.5, n_members - 0.5)
    ends = [max(f) for f, _ in curves.values() if len(f)] + [r["env_step"] for r in lineage]
    ax_tree.set_xlim(0, max(ends, default=1) * 1.05)
    for ax in (ax_eval, ax_tree):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path


def learning_curve_png(
    episode_returns: list[float],
    episode_end_steps: list[int],
    evals: list[dict],
    path: Path,
    title: str = "",
) -> Path:
    """Training returns, their 100-episode mean, evaluation points and the 300 line.

    The x axis is environment frames: pass the episode ends in frames.
    """
    # agg_figure, not pyplot: every run's end also imports 0.35 s less of matplotlib.
    fig, ax = agg_figure((8, 4.5))
    steps = np.asarray(episode_end_steps, dtype=float)
    returns = np.asarray(episode_returns, dtype=float)
    if len(returns):
        ax.plot(steps, returns, ".", ms=3, alpha=0.35, color="tab:blue", label="episode return")
        window = np.minimum(np.arange(1, len(returns) + 1), 100)
        mean100 = np.array(
            [returns[max(0, i + 1 - w) : i + 1].mean() for i, w in enumerate(window)]
        )
        ax.plot(steps, mean100, color="tab:blue", lw=2, label="100-episode mean")
    if evals:
        ax.errorbar(
            [e.get("env_step", e["step"]) for e in evals],
            [e["mean"] for e in evals],
            yerr=[e["std"] for e in evals],
            fmt="o-",
            color="tab:orange",
            ms=4,
            capsize=2,
            label="deterministic eval",
        )
    ax.axhline(SOLVED_THRESHOLD, color="tab:green", ls="--", lw=1, label="solved (300)")
    ax.set_xlabel("env step")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def checkpoint_curve_png(state: dict, path: Path, title: str = "") -> Path:
    """:func:`learning_curve_png` of a full training checkpoint (``latest.pt``, ``final.pt``)."""
    state = upgrade(state)
    return learning_curve_png(
        state["episode_returns"], state["episode_end_env_steps"], state["evals"], path, title
    )
