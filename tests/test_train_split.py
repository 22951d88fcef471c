"""A population on several cores: ``tatd3 train`` splits its members into populations, one
process each (tatd3/train_split.py), and each member trains what it would unsplit."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest
from conftest import FAST, TATD3, _one_thread_env, run_cli

from tatd3.population import member_configs
from tatd3.train_split import layout

ARGS = [o for o in FAST if not o.startswith(("train.workers", "train.total_steps"))]
ARGS += ["train.total_steps=1000", "train.eval_every=500", "train.seeds=[0,1,2]"]
KEYS = ("total_steps", "episodes", "final_eval_mean", "best_eval_mean", "evals")


def _step(pop_dir) -> int:
    path = pop_dir / "population.json"
    try:
        return json.loads(path.read_text())["step"] if path.is_file() else 0
    except json.JSONDecodeError:
        return 0


@pytest.mark.slow
def test_a_split_population_trains_each_member_as_unsplit_and_resumes_after_a_kill(tmp_path):
    whole = run_cli("train", *ARGS, "train.workers=1", f"hydra.run.dir={tmp_path / 'whole'}",
                    cwd=tmp_path)  # fmt: skip
    assert whole.returncode == 0, whole.stderr
    assert (
        "training 3 member(s) as one population in this process (train.workers=1:"
        in (whole.stdout.splitlines()[0])
    )
    # Split in two, and every process of it SIGKILLed at once (a lost machine) once the
    # larger part has checkpointed past step 400.
    split = tmp_path / "split"
    proc = subprocess.Popen(
        [*TATD3, "train", *ARGS, "train.workers=2", f"hydra.run.dir={split}"], cwd=tmp_path,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_one_thread_env(),
        start_new_session=True,
    )  # fmt: skip
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None and _step(split / "pop0") < 400:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    out, _ = proc.communicate()
    first = out.splitlines()[0]
    assert first.startswith("training 3 members as 2 populations (2 + 1), a process and 1 torch "
                            "thread(s) each (train.workers=2: "), first  # fmt: skip
    assert 400 <= _step(split / "pop0") < 1000
    plan = json.loads((split / "workers.json").read_text())
    assert [g["members"] for g in plan["groups"]] == [[0, 2], [1]]
    # The members' dirs are where an unsplit population puts them.
    assert sorted(p.name for p in split.glob("m*-s*")) == ["m0-s0", "m1-s1", "m2-s2"]
    resumed = run_cli("train", f"resume={split}", cwd=tmp_path, process=True)
    assert resumed.returncode == 0, resumed.stderr
    assert f"population {split}: 3 members" in resumed.stdout
    for name in ("m0-s0", "m1-s1", "m2-s2"):
        a = json.loads((tmp_path / "whole" / name / "summary.json").read_text())
        b = json.loads((split / name / "summary.json").read_text())
        for key in KEYS:
            assert a[key] == b[key], (name, key)


def test_auto_layout_is_a_population_a_core_with_one_thread_each(make_config):
    config = make_config("train.workers=0", "train.seeds=[0,1,2,3,4]")
    members = member_configs(config)
    cpus = sorted(os.sched_getaffinity(0))
    try:
        os.sched_setaffinity(0, cpus[:1])
        parts, _, line = layout(config, members)
        assert (
            parts == 1 and "one population in this process (train.workers=auto: 1 core(s)" in line
        )
        if len(cpus) >= 2:  # what two cores get
            os.sched_setaffinity(0, cpus[:2])
            parts, threads, line = layout(config, members)
            assert (parts, threads) == (2, 1)
            assert "as 2 populations (3 + 2), a process and 1 torch thread(s) each" in line
            two = make_config("train.workers=0", "train.threads=2", "train.seeds=[0,1]")
            assert layout(two, member_configs(two))[0] == 1  # two threads: one a process
    finally:
        os.sched_setaffinity(0, cpus)
    many = make_config("train.workers=4", "train.seeds=[0,1]")
    assert layout(many, member_configs(many))[:2] == (2, 1)  # capped by the members
