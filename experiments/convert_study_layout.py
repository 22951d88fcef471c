"""Move a study's MLflow runs into one experiment of their own (tatd3.publish.layout).

    python experiments/convert_study_layout.py experiments/results/future_work/mlflow.db \
        future_work --storage experiments/results/future_work/optuna.db
    python experiments/convert_study_layout.py experiments/results/mlflow.db pbt_future_work

Result: the published stores in this layout (2026-12-21): experiments/results/future_work/
mlflow.db (the future-work study, 86 runs) and experiments/results/mlflow.db (the PBT
study's 8 members).
"""

from __future__ import annotations

import argparse
import json
import sys

from tatd3.errors import UserError
from tatd3.publish.layout import convert_study, objective_values


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", help="the sqlite MLflow store (a file)")
    parser.add_argument("study")
    parser.add_argument("--storage", help="the study's Optuna storage: objectives from it")
    args = parser.parse_args()
    try:
        values = objective_values(f"sqlite:///{args.storage}", args.study) if args.storage else {}
        done = convert_study(f"sqlite:///{args.store}", args.study, values)
    except UserError as exc:
        print(f"convert_study_layout: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(done))
    return 0


if __name__ == "__main__":
    sys.exit(main())
