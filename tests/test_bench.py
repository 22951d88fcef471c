"""``tatd3 bench --json`` on a tiny budget: every docs/design.md key, and sane figures."""

import json
import os

import pytest
from conftest import refused, run_cli

DESIGN_KEYS = {
    "tatd3_steps_per_s",
    "td3_mode_steps_per_s",
    "sb3_td3_steps_per_s",
    "sbx_td3_steps_per_s",
    "ratio",
    "ratio_td3_mode",
    "ratio_sbx",
    "update_flops",
    "gemm_flops_per_s",
    "roofline_fraction",
    "machine",
}


@pytest.mark.slow
def test_bench_json_has_every_key(tmp_path):
    """With bf16 forced to count as emulated (``TATD3_NATIVE_BF16=0``): the case of a Zen 2/3,
    checked on every CPU. Its bf16 rows are marked, measure a tenth of the steps, and stay
    below a ceiling that is never bf16's emulated rate alone."""
    scratch = tmp_path / "tmp"  # where the bench's MLflow stores and population dirs go
    scratch.mkdir()
    out = run_cli(
        "bench",
        "--json",
        "steps=100",
        "rounds=1",
        "threads=1",
        "learning_starts=300",
        "eval_episodes=2",
        "population=1,2",
        cwd=tmp_path,
        timeout=600,
        env={"TMPDIR": str(scratch), "TATD3_NATIVE_BF16": "0"},
        process=True,  # its own TMPDIR (tempfile reads it once a process) and worker pool
    )
    assert out.returncode == 0, out.stderr
    # ... and they are gone at the end (torch may keep its own inductor cache there).
    assert [p.name for p in scratch.iterdir() if p.name.startswith("tatd3")] == []
    result = json.loads(out.stdout)  # the JSON alone on stdout
    assert DESIGN_KEYS <= result.keys()
    for key in ("tatd3_steps_per_s", "td3_mode_steps_per_s", "gemm_flops_per_s"):
        assert result[key] > 0
    # TATD3 (2 actors through min(Q1, Q2)) does more work per update than TD3 mode.
    assert result["update_flops"] > result["update_flops_td3_mode"] > 0
    # A whole step's update FLOPs cannot outrun the measured GEMM rate...
    assert 0 < result["roofline_fraction"] < 1.0
    # The ceiling is a step whose update runs at the GEMM rate and whose other phases cost
    # what they cost here. Whether it is above the measured rate compares two timings taken
    # at different moments (the bench reports it); the test checks the ceiling is that sum.
    for mode, suffix in (("tatd3", ""), ("td3_mode", "_td3_mode")):
        parts = result["ms_per_step"][mode]
        rest_s = (
            sum(v for k, v in parts.items() if k not in ("critic_update", "actor_update")) / 1e3
        )
        update_s = result[f"update_flops{suffix}"] / result["gemm_flops_per_s"]
        assert result[f"roofline_steps_per_s{suffix}"] == pytest.approx(1 / (update_s + rest_s))
        assert 0 < rest_s and result[f"roofline_steps_per_s{suffix}"] < 1 / update_s
    for peer, ratio in (("sb3_td3", "ratio"), ("sbx_td3", "ratio_sbx")):
        if result[f"{peer}_steps_per_s"] is None:
            assert f"{peer} skipped" in out.stderr and result[ratio] is None
        else:
            assert result[ratio] > 0
    assert set(result["ms_per_step"]["tatd3"]) == {
        "env",
        "action",
        "sample",
        "logging",
        "critic_update",
        "actor_update",
    }

    rows = {(r["size"], r["precision"]): r["member_steps_per_s"] for r in result["population"]}
    assert set(rows) == {(1, "fp32"), (1, "bf16"), (2, "fp32"), (2, "bf16")}
    assert all(rate > 0 for rate in rows.values())
    # Beside every rate, its fraction of what the measured GEMM rate allows (below 1: the
    # whole step, env and all, cannot beat its update's FLOPs at the GEMM rate).
    assert all(0 < r["roofline_fraction"] < 1 for r in result["population"])
    measured = {r["precision"]: (r["steps"], r["emulated"]) for r in result["population"]}
    assert measured == {"fp32": (100, False), "bf16": (10, True)}
    # A row per size of at least the cores, split into a process a core (fp32 alone: bf16
    # counts as emulated here).
    cores = len(os.sched_getaffinity(0))
    split = result["population_split"]
    assert [(r["size"], r["precision"]) for r in split] == ([(2, "fp32")] if cores == 2 else [])
    assert all(0 < r["roofline_fraction"] < 1 and r["member_steps_per_s"] > 0 for r in split)
    for r in result["population"]:  # bf16's ceiling is at least fp32's
        assert r["ceiling_flops_per_s"] >= 0.5 * result["gemm_flops_per_s"] > 0
    assert result["sweep_today_steps_per_s"] > 0
    assert "cpu capability" in result["machine"]
    assert "bf16 instructions no (emulated" in result["machine"]


def test_bf16_ceiling_is_never_below_fp32s():
    """bf16's ceiling is the larger of its own rate and fp32's, native or emulated."""
    from tatd3.bench import ceiling_flops_per_s

    assert ceiling_flops_per_s("fp32", n=128, repeats=2, fp32=5e9) == 5e9
    assert ceiling_flops_per_s("bf16", n=128, repeats=2, fp32=1e15) == 1e15
    assert ceiling_flops_per_s("bf16", n=128, repeats=2, fp32=1.0) > 1.0


def test_bench_bad_precision_is_one_line(tmp_path):
    out = refused("bench", "precision=fp8", cwd=tmp_path)
    assert out.returncode == 2
    assert out.stderr.strip() == "tatd3: error: precision='fp8' is not one of: fp32, bf16"
    out = refused("bench", "population=4,x", cwd=tmp_path)
    assert out.returncode == 2 and "population='4,x'" in out.stderr
