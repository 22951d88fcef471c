"""The training loop: determinism, resume, summary, stopping rules."""

from __future__ import annotations

import json

import pytest

from tatd3.checkpoint import load_checkpoint
from tatd3.logger import RunLogger
from tatd3.train import StopTraining, episodes_to_threshold, train


class RecordingLogger(RunLogger):
    """Keeps every metric the loop logs (our own logger interface, not a tracker)."""

    def __init__(self):
        self.metrics: list[tuple[int, str, float]] = []
        self.status = None

    def log_metrics(self, metrics, step):
        self.metrics.extend((step, k, v) for k, v in metrics.items())

    def finish(self, status, error=None):
        self.status = status


def test_same_seed_gives_identical_returns_and_losses_over_5000_steps(make_config, tmp_path):
    cfg = make_config(
        "train.total_steps=5000",
        "train.learning_starts=500",
        "train.eval_every=2500",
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
    assert len(losses) >= 15 and len(returns) == 25
    other = make_config("train.total_steps=5000", "train.learning_starts=500", "train.seed=1")
    logger = RecordingLogger()
    train(other, tmp_path / "c", logger=logger)
    assert [v for _, k, v in logger.metrics if k == "train/episode_return"] != returns


def test_stopped_then_resumed_run_equals_uninterrupted(make_config, tmp_path):
    cfg = make_config(
        "train.total_steps=1000", "train.checkpoint_every=200", "train.keep_eval_policies=true"
    )
    full = train(cfg, tmp_path / "full")

    def stop_at_600(step, value):
        if step == 600:
            raise StopTraining("simulated kill")

    logger = RecordingLogger()
    with pytest.raises(StopTraining):
        train(cfg, tmp_path / "cut", report=stop_at_600, logger=logger)
    assert logger.status == "KILLED"
    assert load_checkpoint(tmp_path / "cut/checkpoints/latest.pt")["step"] == 400
    resumed = train(cfg, tmp_path / "cut", resume=True)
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


def test_max_episodes_stops_first(make_config, tmp_path):
    summary = train(make_config("train.total_steps=5000", "train.max_episodes=2"), tmp_path)
    assert summary["episodes"] == 2 and summary["total_steps"] == 400


def test_schedules_and_options_run(make_config, tmp_path):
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
    assert summary["total_steps"] == 600 and summary["episodes"] == 6  # 100 steps x 2 frames
    # Metrics and the summary count environment frames, which is what peers report.
    assert summary["env_steps"] == 1200
    assert [e["env_step"] for e in summary["evals"]] == [600, 1200]
    ends = [s for s, k, _ in logger.metrics if k == "train/episode_return"]
    assert ends == [200, 400, 600, 800, 1000, 1200]


def test_episodes_to_300():
    assert episodes_to_threshold([400.0] * 99) is None
    assert episodes_to_threshold([0.0] * 50 + [400.0] * 200) == 50 + 75
    assert episodes_to_threshold([299.0] * 300) is None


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
