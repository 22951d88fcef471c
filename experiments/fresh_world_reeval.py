"""Re-evaluate every published ``policy.pt`` on the same 100 test episodes, now that each
Box2D episode runs in a new world (``tatd3.envs.FreshBox2DWorld``), beside the figure it was
published with (its ``eval.json``, measured when gymnasium's one world was reused for every
episode and an episode's return depended on the episodes before it on that env).

    python experiments/fresh_world_reeval.py [--out experiments/results/fresh_world_reeval.csv]

One torch thread, as ``tatd3 evaluate``. Writes one row per published folder: the old and
new mean, median, min and the number of episodes below 290.

Result: experiments/results/fresh_world_reeval.csv: in new worlds the 12 published policies'
medians moved by at most 0.5 and their means by -5.0 to +30.1 (docs/usage.md, "Evaluate").
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

RESULTS = Path(__file__).resolve().parent / "results"


def stats(returns: list[float]) -> dict:
    r = np.asarray(returns, dtype=float)
    return {"mean": r.mean(), "median": float(np.median(r)), "min": r.min(),
            "below_290": int((r < 290).sum())}  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=RESULTS / "fresh_world_reeval.csv")
    args = parser.parse_args()
    rows = []
    for folder in sorted(p.parent for p in RESULTS.glob("*/policy.pt")):
        old = json.loads((folder / "eval.json").read_text())
        with tempfile.TemporaryDirectory() as tmp:
            policy = Path(tmp) / "policy.pt"
            shutil.copy(folder / "policy.pt", policy)
            cmd = [sys.executable, "-m", "tatd3.cli", "evaluate", f"checkpoint={policy}",
                   f"episodes={old['episodes']}", f"seed={old.get('seed', 0)}"]  # fmt: skip
            subprocess.run(cmd, check=True, capture_output=True, text=True)
            new = json.loads((Path(tmp) / "eval.json").read_text())
        row = {"run": folder.name, "episodes": old["episodes"]}
        for tag, ev in (("old", old), ("new", new)):
            row.update({f"{k}_{tag}": v for k, v in stats(ev["returns"]).items()})
        row["mean_change"] = row["mean_new"] - row["mean_old"]
        rows.append(row)
        print(f"{folder.name}: {row['mean_old']:.1f} -> {row['mean_new']:.1f}", flush=True)
    table = pd.DataFrame(rows)
    table.to_csv(args.out, index=False, float_format="%.2f")
    change = table["mean_change"]
    print(
        f"wrote {args.out} ({platform.machine()}): mean change {change.mean():+.2f} "
        f"(min {change.min():+.2f}, max {change.max():+.2f})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
