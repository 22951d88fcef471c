"""The training loop: determinism, resume, summary, stopping rules."""

from __future__ import annotations

import json

import pytest

from tatd3.checkpoint import load_checkpoint, save_checkpoint
from tatd3.errors import StopTraining, UserError
from tatd3.logger import RunLogger
from tatd3.process import bf16_warning, native_bf16
from tatd3.run import episodes_to_threshold
from tatd3.status import stuck_note, window_rate
from tatd3.train import train


class RecordingLogger(RunLogger):
    """Keeps every metric the loop logs (our own logger interface, not a tracker)."""

    def __init__(self):
        self.metrics: list[tuple[int, str, float]] = []
        self.status = None

    def log_metrics(self, metrics, step):
        self.metrics.extend((step, k, v) for k, v in metrics.items())

    def finish(self, status, error=None):
        self.status = status


@pytest.mark.slow
def test_same_seed_gives_identical_returns_and_losses_over_2500_steps(make_config, tmp_path):
    cfg = make_config(
        "train.total_steps=2500",
        "train.learning_starts=500",
        "train.eval_every=1250",
        "train.log_every=250",
    )
    logs = []
    for name in ("a", "b"):
        logger = RecordingLogger()
        train(cfg, tmp_path / name, logger=logger)
        logs.append([(s, k, v) for s, k, v in logger.metrics if k != "train/steps_per_s"])
    assert logs[0] == logs[1]
    losses = [v for _, k, v in logs[0] if k == "train/critic_loss"]
    returns = [v for _, k, v in logs[0] if k == "train/episode_return"]
    assert len(losses) >= 7 and len(returns) == 12
    # Another seed parts from it within its first 1500 steps (7 episodes).
    other = make_config("train.total_steps=1500", "train.learning_starts=500", "train.seed=1")
    logger = RecordingLogger()
    train(other, tmp_path / "c", logger=logger)
    others = [v for _, k, v in logger.metrics if k == "train/episode_return"]
    assert len(others) == 7 and others != returns[:7]


@pytest.mark.slow
def test_stopped_then_resumed_run_equals_uninterrupted(make_config, tmp_path):
    cfg = make_config(
        "train.total_steps=1000", "train.checkpoint_every=200", "train.keep_eval_policies=true"
    )
    full = train(cfg, tmp_path / "full")

    def stop_at_600(progress):
        if progress.step == 600:
            raise StopTraining("simulated kill")

    logger = RecordingLogger()
    with pytest.raises(StopTraining):
        train(cfg, tmp_path / "cut", report=stop_at_600, logger=logger)
    assert logger.status == "KILLED"
    cut = load_checkpoint(tmp_path / "cut/checkpoints/latest.pt")
    assert cut["step"] == 400 and cut["cpu_s"] > 0
    resumed = train(cfg, tmp_path / "cut", resume=True)
    assert resumed["cpu_s"] > cut["cpu_s"]  # CPU seconds go on across the resume
    for key in ("total_steps", "episodes", "final_eval_mean", "best_eval_mean", "evals"):
        assert resumed[key] == full[key], key
    a = load_checkpoint(tmp_path / "full/checkpoints/final.pt")
    b = load_checkpoint(tmp_path / "cut/checkpoints/final.pt")
    assert a["episode_returns"] == b["episode_returns"]
    for key, value in a["agent"]["actor"].items():
        assert (value == b["agent"]["actor"][key]).all(), key
    # One policy per evaluation, named by env frames; the resumed run rewrote the replayed one.
    kept = sorted(p.name for p in (tmp_path / "full/checkpoints/evals").iterdir())
    assert kept == [f"{e['env_step']:09d}.pt" for e in full["evals"]]
    assert kept == sorted(p.name for p in (tmp_path / "cut/checkpoints/evals").iterdir())
    for name, evaluation in zip(kept, full["evals"], strict=True):
        x = load_checkpoint(tmp_path / "full/checkpoints/evals" / name)
        y = load_checkpoint(tmp_path / "cut/checkpoints/evals" / name)
        assert x["eval_mean"] == y["eval_mean"] == evaluation["mean"] and x["kind"] == "policy"
        assert all((v == y["actor"][k]).all() for k, v in x["actor"].items())


def test_summary_and_run_directory(make_config, tmp_path):
    cfg = make_config("train.total_steps=600")
    summary = train(cfg, tmp_path)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == summary
    for key in (
        "env_id",
        "n_actors",
        "seed",
        "total_steps",
        "episodes",
        "final_eval_mean",
        "best_eval_mean",
        "wall_s",
        "cpu_s",
        "machines",
        "steps_per_s",
        "mlflow_run_id",
        "episodes_to_300",
        "env_steps",
        "env_steps_to_300",
        "wall_s_to_300",
    ):
        assert key in summary
    assert summary["env_id"] == "Pendulum-v1" and summary["total_steps"] == 600
    assert summary["episodes"] == 3 and summary["mlflow_run_id"] is None
    assert summary["env_steps"] == 600 and summary["env_steps_to_300"] is None
    assert [e["step"] for e in summary["evals"]] == [300, 600]
    assert {p.name for p in (tmp_path / "checkpoints").iterdir()} == {
        "latest.pt",
        "best.pt",
        "final.pt",
    }
    assert load_checkpoint(tmp_path / "checkpoints/best.pt")["kind"] == "policy"


def test_a_checkpoint_without_cpu_seconds_resumes_with_them_unknown(make_config, tmp_path):
    """Checkpoints from before cpu_s was kept resume; the run's CPU seconds are then unknown
    (null), not this process's alone."""
    cfg = make_config("train.total_steps=600", "train.checkpoint_every=200", "train.eval_every=200")

    def stop_at_400(progress):
        if progress.step == 400:
            raise StopTraining("simulated kill")

    with pytest.raises(StopTraining):
        train(cfg, tmp_path, report=stop_at_400, logger=RecordingLogger())
    latest = tmp_path / "checkpoints/latest.pt"
    state = load_checkpoint(latest)
    del state["cpu_s"], state["machines"]
    save_checkpoint(latest, state)
    summary = train(cfg, tmp_path, resume=True)
    assert summary["total_steps"] == 600 and summary["cpu_s"] is None
    from tatd3.process import machine_name

    # The machines as well: the part before the resume ran on one not recorded.
    assert summary["machines"] == [None, machine_name()]
    assert summary["wall_s"] > 0


def test_max_episodes_stops_first(make_config, tmp_path):
    summary = train(make_config("train.total_steps=5000", "train.max_episodes=2"), tmp_path)
    assert summary["episodes"] == 2 and summary["total_steps"] == 400


def test_the_progress_bar_counts_to_the_budget_that_binds(make_config, tmp_path, capsys):
    """3 episodes of 200 steps under a 5,000-step cap: once an episode has ended the bar's
    total is 600 (its ETA with it), and it ends at 600/600."""
    import re

    cfg = make_config("train.total_steps=5000", "train.max_episodes=3", "train.progress=true")
    train(cfg, tmp_path)
    bar = capsys.readouterr().err
    counts = [(int(a), int(b)) for a, b in re.findall(r"\| *(\d+)/(\d+) \[", bar)]
    assert counts[-1] == (600, 600)
    assert {total for done, total in counts if done > 200} == {600}
    assert "sps=" not in bar  # the bar's own rate is the recent one; no second, stale one


def test_steps_left_follows_whichever_budget_binds():
    from types import SimpleNamespace

    from tatd3.status import steps_left

    def member(step, total, max_episodes, lengths, ep_len=0):
        train = SimpleNamespace(total_steps=total, max_episodes=max_episodes)
        return SimpleNamespace(
            config=SimpleNamespace(train=train), step=step, ep_len=ep_len,
            episode_lengths=lengths, episode_returns=[0.0] * len(lengths),
        )  # fmt: skip

    assert steps_left([member(1000, 150_000, 300, [100] * 10)]) == 29_000  # episodes bind
    assert steps_left([member(1000, 150_000, 300, [100] * 10, ep_len=40)]) == 28_960
    assert steps_left([member(140_000, 150_000, 300, [500] * 10)]) == 10_000  # steps bind
    assert steps_left([member(1000, 150_000, None, [100] * 10)]) == 149_000
    assert steps_left([member(0, 5000, 3, [])]) == 5000  # no episode ended: the cap
    # A population: the last member to finish.
    assert (
        steps_left([member(1000, 9000, 20, [100] * 10), member(1000, 9000, 20, [10] * 10)]) == 1000
    )


@pytest.mark.slow
def test_schedules_and_options_run(make_config, tmp_path, capsys):
    cfg = make_config(
        "agent.noise_schedule=exponential",
        "agent.exploration_noise_final=0.01",
        "agent.noise_decay_steps=300",
        "agent.lr_schedule=cosine",
        "agent.n_actors=3",
        "agent.action_selection=best_q",
        "env.reward_scale=0.1",
        "env.action_repeat=2",
        "train.utd=2",
        "agent.precision=bf16",
    )
    logger = RecordingLogger()
    summary = train(cfg, tmp_path, logger=logger)
    # bf16 on a CPU that emulates it says so, once (this machine's /proc/cpuinfo decides).
    warned = capsys.readouterr().err.count("agent.precision=bf16 on a CPU without bf16")
    assert warned == (1 if native_bf16() is False else 0)
    assert summary["total_steps"] == 600 and summary["episodes"] == 6  # 100 steps x 2 frames
    # Metrics and the summary count environment frames, which is what peers report.
    assert summary["env_steps"] == 1200
    assert [e["env_step"] for e in summary["evals"]] == [600, 1200]
    ends = [s for s, k, _ in logger.metrics if k == "train/episode_return"]
    assert ends == [200, 400, 600, 800, 1000, 1200]


def test_bf16_warning_names_the_missing_instructions():
    assert native_bf16("processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16\n") is True
    assert native_bf16("flags\t\t: fpu avx2 amx_tile amx_bf16\n") is True
    assert native_bf16("flags\t\t: fpu avx2 fma avx512f\n") is False  # Zen 2/3, Skylake
    assert native_bf16("processor\t: 0\n") is None  # no flags line: unknown, no warning
    for precisions, native in ((["fp32", "fp32"], False), (["fp32", "bf16"], True),
                               (["bf16"], None)):  # fmt: skip
        assert bf16_warning(precisions, native) is None
    line = bf16_warning(["fp32", "bf16"], False)
    assert "\n" not in line and "avx512_bf16 or amx_bf16" in line and "agent.precision=fp32" in line


def test_native_bf16_can_be_forced_either_way(monkeypatch):
    """``TATD3_NATIVE_BF16`` decides over /proc/cpuinfo, and ``auto`` follows it."""
    from tatd3.process import resolve_precision

    for value, native in (("0", False), ("1", True)):
        monkeypatch.setenv("TATD3_NATIVE_BF16", value)
        assert native_bf16() is native
        assert resolve_precision("auto", "cpu", native_bf16()) == ("bf16" if native else "fp32")
    # A text to parse is this CPU's or a test's, never overridden.
    assert native_bf16("flags\t\t: fpu avx2\n") is False


def test_stuck_note_names_members_with_the_same_return_for_100_episodes():
    falls = [-116.0 + 0.01 * (i % 7) for i in range(150)]  # falls at once, every episode
    walking = [-100.0 + i for i in range(150)]
    short = [-116.0] * 99  # too few episodes to say
    note = stuck_note({"t57-s1002": falls, "t57-s1000": walking, "m3-s3": short})
    assert note == "stuck (the same return for 100 episodes): t57-s1002 at -116.0"
    # One episode that differs among the last 100 is enough to not be stuck.
    assert stuck_note({"a": [*falls, 5.0]}) == "" and stuck_note({}) == ""


def test_episodes_to_300():
    assert episodes_to_threshold([400.0] * 99) is None
    assert episodes_to_threshold([0.0] * 50 + [400.0] * 200) == 50 + 75
    assert episodes_to_threshold([299.0] * 300) is None


@pytest.mark.slow
def test_pendulum_learns(make_config, tmp_path):
    cfg = make_config(
        "agent.hidden_sizes=[64,64]",
        "agent.batch_size=128",
        "train.total_steps=6000",
        "train.learning_starts=500",
        "train.eval_every=2000",
        "train.eval_episodes=5",
    )
    summary = train(cfg, tmp_path)
    # A random or untrained policy scores about -1200 to -1500 on Pendulum.
    evals = [e["mean"] for e in summary["evals"]]
    assert evals[-1] > -800 and evals[-1] > evals[0] + 300, summary["evals"]


@pytest.mark.slow
def test_schedule_changes_values_at_its_step_and_resumes_exactly(make_config, tmp_path):
    schedule = (
        "train.schedule=[{step:500,agent.actor_lr:1.0e-4,agent.batch_size:16,"
        "agent.exploration_noise:0.3}]"
    )
    base = ("train.total_steps=1000", "train.log_every=100", "train.eval_every=500")
    plain_log, sched_log = RecordingLogger(), RecordingLogger()
    train(make_config(*base), tmp_path / "plain", logger=plain_log)
    cfg = make_config(*base, schedule)
    full = train(cfg, tmp_path / "full", logger=sched_log)

    def losses(log, before):
        return [
            (s, v) for s, k, v in log.metrics if k == "train/critic_loss" and (s <= 500) == before
        ]

    # The same run up to the step; from then on the new values train it.
    assert losses(plain_log, True) == losses(sched_log, True)
    assert losses(plain_log, False) != losses(sched_log, False)
    final = load_checkpoint(tmp_path / "full/checkpoints/final.pt")
    assert final["config"]["agent"]["actor_lr"] == 1.0e-4
    assert final["config"]["agent"]["batch_size"] == 16
    assert final["agent"]["actor_optimizer"]["param_groups"][0]["lr"] == 1.0e-4
    # config.yaml keeps what was asked for: the start values and the schedule.
    asked = (tmp_path / "full/config.yaml").read_text()
    assert "actor_lr: 0.001" in asked and "step: 500" in asked

    def stop_at_900(progress):  # the checkpoint at 800 is past the change
        if progress.step >= 900:
            raise StopTraining("simulated kill")

    cfg_cut = make_config(*base, schedule, "train.eval_every=100")
    cfg_full = make_config(*base, schedule, "train.eval_every=100")
    full = train(cfg_full, tmp_path / "full100")
    with pytest.raises(StopTraining):
        train(cfg_cut, tmp_path / "cut", report=stop_at_900)
    assert load_checkpoint(tmp_path / "cut/checkpoints/latest.pt")["step"] == 800
    resumed = train(cfg_cut, tmp_path / "cut", resume=True)
    assert resumed["evals"] == full["evals"]


def test_schedule_refuses_keys_it_cannot_change(make_config):
    with pytest.raises(UserError, match="train.schedule key='agent.n_actors'"):
        make_config("train.schedule=[{step:5,agent.n_actors:3}]")
    with pytest.raises(UserError, match="agent.tau=3"):
        make_config("train.schedule=[{step:5,agent.tau:3}]")
    with pytest.raises(UserError, match="steps increase"):
        make_config("train.schedule=[{step:5,agent.tau:0.1},{step:5,agent.tau:0.2}]")


def test_status_rate_is_over_the_last_lines_not_since_the_start():
    from collections import deque

    # 1000 fast random-action steps in the first 10 s, then 100 steps per 10 s.
    points = deque([(0.0, 0)], maxlen=3)  # the rate since the third line back
    rates = [window_rate(points, t, s) for t, s in ((10, 1000), (20, 1100), (30, 1200), (40, 1300))]
    assert rates[:3] == [100.0, 55.0, 40.0]  # since the start, until the window is full
    assert rates[3] == 10.0  # then over the last 3 intervals: the fast start has dropped out
    # Better: the random-action steps before learning starts never count at all.
    points = deque([(0.0, 0)], maxlen=3)
    rates = [window_rate(points, t, s, since=1000) for t, s in ((10, 1000), (20, 1100), (30, 1200))]
    assert rates == [None, 10.0, 10.0]  # untimed until a point at or past the start


def test_machine_name_tells_the_cpu_generation_from_cpuinfo():
    import os

    import torch

    from tatd3.process import machine_name

    zen3 = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\n"
    zen3 += "model name\t: AMD EPYC\n\nprocessor\t: 1\ncpu family\t: 26\nmodel\t\t: 9\n"
    tail = f", {os.cpu_count()} cores, torch {torch.__version__}"
    # The first processor's block; "AMD EPYC" alone would not tell Zen 3 from Zen 4.
    assert machine_name(zen3) == "AMD EPYC (family 25 model 1)" + tail
    spr = "cpu family\t: 6\nmodel\t\t: 143\nmodel name\t: Intel(R) Xeon(R) Platinum 8481C CPU\n"
    assert machine_name(spr) == "Intel(R) Xeon(R) Platinum 8481C CPU (family 6 model 143)" + tail
    assert machine_name("flags\t: fpu\n").endswith(tail)  # no model: still one line


@pytest.mark.slow
def test_precision_auto_follows_the_rule_and_records_what_ran(make_config, tmp_path):
    """``agent.precision=auto``: bf16 on a CPU with bf16 instructions, fp32 where torch would
    emulate it, and on CUDA; a run and a population record what they trained in."""
    import yaml

    from tatd3.population import member_configs
    from tatd3.process import resolve_precision
    from tatd3.train import train_population

    assert resolve_precision("auto", "cpu", True) == "bf16"
    assert (
        resolve_precision("auto", "cpu", False) == resolve_precision("auto", "cpu", None) == "fp32"
    )
    assert resolve_precision("auto", "cuda", True) == "fp32"
    assert resolve_precision("fp32", "cpu", True) == "fp32"
    assert resolve_precision("bf16", "cpu", False) == "bf16"
    ran = resolve_precision("auto", "cpu", native_bf16())
    config = make_config("agent.precision=auto", "train.total_steps=300", "train.eval_every=300")
    summary = train(config, tmp_path / "solo")
    assert summary["precision"] == ran
    saved = yaml.safe_load((tmp_path / "solo" / "config.yaml").read_text())
    assert saved["agent"]["precision"] == ran
    assert (
        load_checkpoint(tmp_path / "solo/checkpoints/final.pt")["config"]["agent"]["precision"]
        == ran
    )
    pop = make_config("agent.precision=auto", "train.total_steps=300", "train.eval_every=300",
                      "train.seeds=[0,1]")  # fmt: skip
    members = member_configs(pop)
    dirs = [tmp_path / "pop" / f"m{i}" for i in range(2)]
    summaries = train_population(members, tmp_path / "pop", dirs)
    assert [s["precision"] for s in summaries] == [ran, ran]
