"""Populations: P members as one stacked agent match P solo agents; kill, resume, evaluate."""

from __future__ import annotations

import dataclasses
import json
import signal
import time

import numpy as np
import pytest
import torch
from conftest import FAST, refused, run_cli, start_cli

from tatd3.agent import TATD3Agent
from tatd3.buffer import Batch, MemberGroup
from tatd3.config import AgentConfig
from tatd3.evaluation import agent_from_checkpoint, evaluate_policy
from tatd3.member import EVAL_SEED_OFFSET
from tatd3.run import load_state

OBS, ACT, B = 5, 2, 24
BASE = AgentConfig(hidden_sizes=[16, 16], batch_size=B)
# Every per-member value the update uses differs between members.
MEMBERS = [
    dataclasses.replace(BASE, actor_lr=1e-3, critic_lr=1e-3, tau=0.005, gamma=0.99),
    dataclasses.replace(BASE, actor_lr=3e-4, critic_lr=2e-3, tau=0.05, gamma=0.9),
    dataclasses.replace(BASE, actor_lr=2e-3, critic_lr=5e-4, tau=0.01, gamma=0.95),
    dataclasses.replace(
        BASE, actor_lr=1e-4, critic_lr=1e-4, tau=0.2, gamma=0.5, policy_noise=0.4, noise_clip=0.2
    ),
]
SEEDS = [0, 7, 11, 12]


def member_batch(seed: int, b: int = B) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(b, OBS, generator=g),
        action=torch.rand(b, ACT, generator=g) * 2 - 1,
        reward=torch.randn(b, generator=g),
        next_obs=torch.randn(b, OBS, generator=g),
        terminated=(torch.rand(b, generator=g) < 0.2).float(),
    )


def stacked(batches: list[Batch]) -> Batch:
    return Batch(
        **{
            f.name: torch.stack([getattr(b, f.name) for b in batches])
            for f in dataclasses.fields(Batch)
            if getattr(batches[0], f.name) is not None
        }
    )


def test_population_member_matches_solo_agent_after_updates():
    cpu = torch.device("cpu")
    pop = TATD3Agent(OBS, ACT, MEMBERS, cpu, SEEDS)
    solos = [TATD3Agent(OBS, ACT, c, cpu, s) for c, s in zip(MEMBERS, SEEDS, strict=True)]
    for step in range(6):
        batches = [member_batch(100 * step + p) for p in range(len(MEMBERS))]
        # Targets on the same noise as the update's: restore every generator afterwards.
        pop_noise = [g.get_state() for g in pop.noise_generators]
        targets = pop.critic_target_value(stacked(batches))
        for g, state in zip(pop.noise_generators, pop_noise, strict=True):
            g.set_state(state)
        for p, solo in enumerate(solos):
            solo_noise = solo.noise_generator.get_state()
            expected = solo.critic_target_value(stacked([batches[p]]))[0]
            torch.testing.assert_close(targets[p], expected, atol=1e-5, rtol=1e-5)
            solo.noise_generator.set_state(solo_noise)
        pop.update(stacked(batches))
        for p, solo in enumerate(solos):
            solo.update(stacked([batches[p]]))
    for p, solo in enumerate(solos):
        state = pop.member_state_dict(p)
        for net in ("actor", "critic", "actor_target", "critic_target"):
            for key, value in getattr(solo, net).state_dict().items():
                torch.testing.assert_close(state[net][key], value, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(
            pop.last_critic_loss[p], solo.last_critic_loss[0], rtol=1e-5, atol=1e-5
        )
        torch.testing.assert_close(
            pop.last_actor_loss[p], solo.last_actor_loss[0], rtol=1e-5, atol=1e-5
        )
        assert pop.member_updates[p] == solo.updates == 6


@pytest.mark.parametrize("actor_q", ["min", "q1"])
def test_members_with_different_batch_sizes_match_solo_agents(actor_q):
    # Groups by batch size (members 0 and 2 share one), and member 3 sits out the first
    # steps as a member still collecting random experience does: it is in no group, and
    # must not move, while the others learn exactly as solo agents with their batch size.
    sizes = [B, 12, B, 6]
    cfgs = [dataclasses.replace(c, batch_size=b, actor_q=actor_q) for c, b in zip(MEMBERS, sizes)]
    cpu = torch.device("cpu")
    pop = TATD3Agent(OBS, ACT, cfgs, cpu, SEEDS)
    solos = [TATD3Agent(OBS, ACT, c, cpu, s) for c, s in zip(cfgs, SEEDS, strict=True)]
    waiting = pop.member_state_dict(3)
    for step in range(6):
        learning = [0, 1, 2] if step < 3 else [0, 1, 2, 3]
        batches = {p: member_batch(100 * step + p, sizes[p]) for p in learning}
        groups = []
        for b in sorted(set(sizes)):
            members = [p for p in learning if sizes[p] == b]
            if members:
                groups.append(MemberGroup(members, stacked([batches[p] for p in members])))
        pop.update(groups, np.isin(np.arange(4), learning))
        for p in learning:
            solos[p].update(stacked([batches[p]]))
        if step == 2:
            assert pop.member_state_dict(3)["updates"] == 0
            for net in ("actor", "critic", "actor_target", "critic_target"):
                for key, value in waiting[net].items():
                    assert torch.equal(pop.member_state_dict(3)[net][key], value)
            solos[3].load_state_dict(pop.member_state_dict(3))
    for p, solo in enumerate(solos):
        state = pop.member_state_dict(p)
        for net in ("actor", "critic", "actor_target", "critic_target"):
            for key, value in getattr(solo, net).state_dict().items():
                torch.testing.assert_close(state[net][key], value, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(pop.last_critic_loss[p], solo.last_critic_loss[0])
        torch.testing.assert_close(pop.last_actor_loss[p], solo.last_actor_loss[0])
        torch.testing.assert_close(pop.last_q_mean[p], solo.last_q_mean[0])
        assert state["updates"] == solo.updates == (6 if p < 3 else 3)


def test_member_with_lr_zero_does_not_move_while_the_others_do():
    members = [dataclasses.replace(BASE, actor_lr=0.0, critic_lr=0.0), BASE, BASE]
    pop = TATD3Agent(OBS, ACT, members, torch.device("cpu"), [0, 1, 2])
    before = [pop.member_state_dict(p) for p in range(3)]
    for step in range(4):
        pop.update(stacked([member_batch(10 * step + p) for p in range(3)]))
    after = [pop.member_state_dict(p) for p in range(3)]
    for net in ("actor", "critic"):
        for key in before[0][net]:
            assert torch.equal(before[0][net][key], after[0][net][key]), (net, key)
            assert not torch.equal(before[1][net][key], after[1][net][key]), (net, key)


def test_inactive_member_keeps_weights_moments_and_counters():
    pop = TATD3Agent(OBS, ACT, [BASE, BASE], torch.device("cpu"), [0, 1])
    before = pop.member_state_dict(1)
    for step in range(3):
        pop.update(stacked([member_batch(step), member_batch(step + 50)]), np.array([True, False]))
    after = pop.member_state_dict(1)
    assert after["updates"] == 0 and pop.member_updates[0] == 3
    for net in ("actor", "critic", "actor_target", "critic_target"):
        for key in before[net]:
            assert torch.equal(before[net][key], after[net][key])
    assert float(after["critic_optimizer"]["state"][0]["step"]) == 0.0


def test_per_member_tau_and_gamma_take_effect():
    low = dataclasses.replace(BASE, tau=0.001, gamma=0.0)
    high = dataclasses.replace(BASE, tau=0.5, gamma=0.99)
    pop = TATD3Agent(OBS, ACT, [low, high], torch.device("cpu"), [3, 3])  # same init
    batch = member_batch(1)
    targets = pop.critic_target_value(stacked([batch, batch]))
    torch.testing.assert_close(targets[0], batch.reward)  # gamma 0: y = r
    assert not torch.allclose(targets[1], batch.reward)
    start = pop.member_state_dict(0)["actor_target"]
    for _ in range(2):
        pop.update(stacked([batch, batch]))
    moved = [
        sum(
            (pop.member_state_dict(p)["actor_target"][k] - start[k]).abs().sum().item()
            for k in start
        )
        for p in (0, 1)
    ]
    assert 0 < moved[0] < moved[1] / 50


def test_per_member_exploration_noise_takes_effect(make_config, tmp_path):
    from tatd3.member import Member
    from tatd3.trainer import Trainer

    quiet = make_config("agent.exploration_noise=0.0", "train.learning_starts=0")
    loud = make_config("agent.exploration_noise=0.5", "train.learning_starts=0", "train.seed=1")
    members = [Member(i, c, tmp_path / f"m{i}", None, _null()) for i, c in enumerate([quiet, loud])]
    trainer = Trainer(members, tmp_path)
    for m in members:
        m.start_clocks()
        m.reset_env()
    greedy = trainer.agent.policy(np.stack([m.obs for m in members])[:, None])[:, 0]
    actions = trainer._actions()
    np.testing.assert_array_equal(actions[0], np.clip(greedy[0], -1, 1))
    assert np.abs(actions[1] - greedy[1]).max() > 0.05


def test_a_replay_that_ends_early_starts_a_new_episode(make_config, tmp_path, capsys):
    """A checkpoint's episode whose replay ends before its last action (it drifted: a
    checkpoint from before Box2D worlds were fresh per episode) is dropped with one line,
    not stepped on at -100 a frame."""
    from tatd3.member import Member

    config = make_config("env=bipedal_walker", "env.action_repeat=3")
    member = Member(0, config, tmp_path / "m0", None, _null())
    member.step = 1  # not the run's first episode
    member.reset_env()
    rng = member.episode_rng
    actions = []
    for _ in range(2000):  # full torque one way: it falls
        action = np.array([1.0, -1.0, 1.0, -1.0], dtype=np.float32)
        actions.append(action)
        _, _, terminated, truncated, _ = member.env.step(action)
        if terminated or truncated:
            break
    assert terminated or truncated
    extra = np.stack(actions + actions[:20])  # 20 actions past the episode's end
    member.replay_episode(rng, extra)
    assert member.ep_len == 0 and member.ep_return == 0.0 and member.episode_actions == []
    err = capsys.readouterr().err
    assert f"ended at action {len(actions)} of {len(extra)}" in err and "dropped" in err


def test_a_finished_member_resumes_without_replaying_its_last_episode(
    make_config, tmp_path, capsys
):
    """A member that reached its episode budget keeps its last episode's actions in its
    final state; a resume of the population must not replay them as an episode in
    progress (it used to, and warned that the replay did not match)."""
    from tatd3.member import Member

    config = make_config("env=bipedal_walker", "env.action_repeat=3", "train.max_episodes=1")
    member = Member(0, config, tmp_path / "m0", None, _null())
    member.start_clocks()
    member.reset_env()
    while True:  # full torque one way: it falls within the budget
        action = np.array([1.0, -1.0, 1.0, -1.0], dtype=np.float32)
        _, _, terminated, truncated, _ = member.env.step(action)
        member.episode_actions.append(action)
        member.step += 1
        if terminated or truncated:
            break
    member.end_episode()
    assert member.budget_reached() and member.episode_actions
    agent = TATD3Agent(member.obs_dim, member.act_dim, config.agent, torch.device("cpu"), 0)
    state = member.full_state(agent)
    resumed = Member(0, config, tmp_path / "m0", None, _null())
    resumed.load(state, agent)
    assert resumed.episode_actions == [] and resumed.episode_returns == member.episode_returns
    assert "did not replay exactly" not in capsys.readouterr().err


def _null():
    from tatd3.logger import NullLogger

    return NullLogger()


POP = [*FAST, "train.total_steps=1000", "train.eval_every=500"]


def _full_and_killed(tmp_path, args: list[str], kill_at: int, total: int, full: bool = True):
    """Train ``args`` uninterrupted into ``full/`` (unless not ``full``), and again into
    ``killed/``, SIGKILLed at the first population checkpoint at or after step ``kill_at``;
    return the killed dir, its manifest and the step its checkpoint holds."""
    if full:
        out = run_cli("train", *args, f"hydra.run.dir={tmp_path / 'full'}", cwd=tmp_path)
        assert out.returncode == 0, out.stderr
    pop_dir = tmp_path / "killed"
    proc = start_cli("train", *args, f"hydra.run.dir={pop_dir}", cwd=tmp_path)
    manifest = pop_dir / "population.json"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if manifest.exists() and json.loads(manifest.read_text())["step"] >= kill_at:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    step = json.loads(manifest.read_text())["step"]
    assert 0 < step < total, step
    return pop_dir, manifest, step


@pytest.mark.slow
def test_population_killed_after_checkpoint_resumes_to_the_uninterrupted_result(tmp_path):
    # Members with different hyperparameters and batch sizes, so that masks and padding
    # are part of what must replay exactly; the second explores with pink noise and learns
    # from 3-step returns (a population mixing n-step and 1-step members), and the
    # checkpoints (every 150 steps) fall mid-episode, so its episode's noise must resume.
    per_member = ("population=[{agent.batch_size:32},{agent.batch_size:16,agent.actor_lr:3.0e-4,"
                  "agent.noise_type:pink,agent.n_step:3}]")  # fmt: skip
    args = [*POP, "train.seeds=[0,1]", per_member, "train.checkpoint_every=150"]
    pop_dir, manifest, step = _full_and_killed(tmp_path, args, kill_at=400, total=1000)
    assert step % 200, step  # mid-episode (Pendulum's are 200 steps)
    # The resume checkpoints on a new grid (every 350 steps, not 150: 700 next, where the
    # old grid would give 600) and trains exactly what the uninterrupted run did.
    proc = start_cli("train", f"resume={pop_dir}", "train.checkpoint_every=350", cwd=tmp_path)
    seen = set()
    while proc.poll() is None:
        seen.add(json.loads(manifest.read_text())["step"])
        time.sleep(0.02)
    assert proc.returncode == 0
    assert 700 in seen and not (seen - {step}) & {600, 800}, (step, seen)
    names = sorted(p.name for p in (tmp_path / "full").glob("m*"))
    assert len(names) == 4
    for name in names:
        a = json.loads((tmp_path / "full" / name / "summary.json").read_text())
        b = json.loads((pop_dir / name / "summary.json").read_text())
        for key in ("total_steps", "episodes", "final_eval_mean", "best_eval_mean", "evals"):
            assert a[key] == b[key], (name, key)


@pytest.mark.slow
def test_walker_population_killed_mid_episode_resumes_to_the_uninterrupted_result(tmp_path):
    """BipedalWalker with action repeat, SIGKILLed: each member's episode in progress is
    replayed in a new env on resume. It used to drift (gymnasium reuses one Box2D world for
    every episode, and the solver follows the world's history), so the resumed run differed,
    and a replay that fell logged an episode of -100 a frame (seen at -40,093)."""
    args = [
        "env.id=BipedalWalker-v3", "env.action_repeat=3", "env.fall_penalty=-10",
        "agent.hidden_sizes=[32,32]", "agent.batch_size=32", "train.total_steps=900",
        "train.learning_starts=100", "train.eval_every=450", "train.eval_episodes=1",
        "train.checkpoint_every=150", "train.threads=1", "train.workers=1", "train.progress=false",
        "tracking.enabled=false", "tracking.video=false", "train.seeds=[0,1]",
    ]  # fmt: skip
    pop_dir, _, step = _full_and_killed(tmp_path, args, kill_at=450, total=900)
    out = run_cli("train", f"resume={pop_dir}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "did not replay exactly" not in out.stderr, out.stderr
    for name in ("m0-s0", "m1-s1"):
        a = json.loads((tmp_path / "full" / name / "summary.json").read_text())
        b = json.loads((pop_dir / name / "summary.json").read_text())
        assert a["episodes"] > 5, a  # episodes ended before the checkpoint: an aged world
        for key in ("total_steps", "episodes", "final_eval_mean", "evals"):
            assert a[key] == b[key], (name, key, step)


@pytest.mark.slow
def test_seeds_population_writes_member_dirs_that_evaluate_like_a_solo_agent(tmp_path):
    pop_dir = tmp_path / "pop"
    args = [*POP, "train.seeds=[0,1,2]", "agent.batch_size=16"]
    out = run_cli("train", *args, f"hydra.run.dir={pop_dir}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    members = sorted(pop_dir.glob("m*-s*"))
    assert [m.name for m in members] == ["m0-s0", "m1-s1", "m2-s2"]
    # No progress bar (train.progress=false): one plain line at each checkpoint, for a log.
    status = [line for line in out.stdout.splitlines() if "checkpoint written" in line]
    assert [line.split()[2].rstrip(",") for line in status] == ["200/1000", "400/1000", "600/1000",
                                                    "800/1000"], out.stdout  # fmt: skip
    assert all("3/3 members running" in line for line in status)
    # The first line (step 200) has no learning step to time yet (learning starts at 100).
    assert "time left once learning steps are timed" in status[0]
    assert all(" member-steps/s, about " in line and " left; " in line for line in status[1:])
    assert "last eval median" in status[-1] and "100-ep training mean median" in status[-1]
    finals, cpus = [], []
    for member in members:
        summary = json.loads((member / "summary.json").read_text())
        cpus.append(summary["cpu_s"])
        state = load_state(member / "checkpoints" / "final.pt")
        agent, config = agent_from_checkpoint(state)
        # A member's batched evaluation equals evaluating it alone, to the last bit.
        alone = evaluate_policy(
            agent.member_policy(0),
            config.env,
            config.train.eval_episodes,
            config.train.seed + EVAL_SEED_OFFSET,
        )
        assert summary["final_eval_mean"] == alone["mean"]
        assert (member / "learning_curve.png").is_file()
        finals.append(summary["final_eval_mean"])
    assert len(set(finals)) == 3  # three seeds, three different agents
    # The members share their process's CPU seconds, each as it finished: at the same step,
    # one after the other (each writes its own outputs, figure included).
    assert 0 < cpus[0] <= cpus[1] <= cpus[2] < 2 * cpus[0], cpus
    # A member's directory resumes on its own as a solo run, with a larger budget.
    latest = load_state(members[1] / "checkpoints" / "latest.pt")
    more = run_cli("train", f"resume={members[1]}", "train.total_steps=1100", cwd=tmp_path)
    assert more.returncode == 0, more.stderr
    # It goes on from its latest checkpoint, and so do its CPU seconds.
    assert json.loads((members[1] / "summary.json").read_text())["cpu_s"] > latest["cpu_s"] > 0


@pytest.mark.parametrize(
    "override,needle",
    [
        (
            "population=[{agent.hidden_sizes:[8,8]},{agent.hidden_sizes:[16,16]}]",
            "agent.hidden_sizes",
        ),
        ("population=[{env.id:Pendulum-v1},{env.id:BipedalWalker-v3}]", "env.id"),
        ("population=[{agent.no_such_key:1}]", "agent.no_such_key"),
    ],
)
def test_key_that_cannot_vary_is_refused_in_one_line(tmp_path, override, needle):
    out = refused("train", *FAST, override, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], out.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_a_finished_member_s_mlflow_run_stays_finished_across_a_resume(tmp_path, mlflow_db):
    """A population with a member that finished before the kill resumes (the resume crashed:
    a finished member had no observation to stack), and that member's MLflow run, which the
    resume opens again but no step closes, keeps the status and end time it had (it stayed
    RUNNING for ever: item 5's seed 2 did); the others close FINISHED as usual."""
    from mlflow.tracking import MlflowClient

    uri = mlflow_db(tmp_path / "mlflow.db")
    args = [*POP, "train.seeds=[0,1]", "train.total_steps=600",
            "population=[{train.total_steps:200},{}]", "tracking.enabled=true",
            f"tracking.uri={uri}"]  # fmt: skip
    pop_dir, manifest, _ = _full_and_killed(tmp_path, args, 400, 600, full=False)
    first = json.loads(manifest.read_text())["members"][0]
    assert first["state"] == "finished", first
    client = MlflowClient(tracking_uri=uri)
    runs = {
        r.data.tags["run_dir"]: r
        for r in client.search_runs([e.experiment_id for e in client.search_experiments()])
    }
    done = runs[str((pop_dir / "m0-s0").resolve())]
    assert done.info.status == "FINISHED"
    out = run_cli("train", f"resume={pop_dir}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    for name in ("m0-s0", "m1-s1"):
        run = client.get_run(runs[str((pop_dir / name).resolve())].info.run_id)
        assert run.info.status == "FINISHED", (name, run.info.status)
    assert client.get_run(done.info.run_id).info.end_time == done.info.end_time


@pytest.mark.slow
def test_a_failed_resume_leaves_a_member_that_had_finished_as_it_was(tmp_path, mlflow_db):
    """A resume that fails before it gets to a finished member (member 0's checkpoint holds a
    broken replay buffer; member 1 had finished) says so in one line that names the
    checkpoint, closes member 0's run FAILED and leaves member 1's FINISHED, with its end time
    (it was marked FAILED: not its failure)."""
    from mlflow.tracking import MlflowClient

    from tatd3.run import RunPaths

    uri = mlflow_db(tmp_path / "mlflow.db")
    args = [*POP, "train.total_steps=600",
            "population=[{},{train.total_steps:200}]", "tracking.enabled=true",
            f"tracking.uri={uri}"]  # fmt: skip
    pop_dir, manifest, step = _full_and_killed(tmp_path, args, 400, 600, full=False)
    members = json.loads(manifest.read_text())["members"]
    assert [m["state"] for m in members] == ["running", "finished"], members
    names = [m["dir"] for m in members]
    path = RunPaths(pop_dir / names[0]).checkpoint_at(step)
    state = torch.load(path, weights_only=False)
    del state["buffer"]["obs"]
    torch.save(state, path)
    client = MlflowClient(tracking_uri=uri)
    runs = {
        r.data.tags["run_dir"]: r
        for r in client.search_runs([e.experiment_id for e in client.search_experiments()])
    }
    broken, done = (runs[str((pop_dir / n).resolve())] for n in names)
    assert done.info.status == "FINISHED"
    out = run_cli("train", f"resume={pop_dir}", cwd=tmp_path)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert str(path) in lines[-1] and "cannot be resumed: KeyError 'obs'" in lines[-1], lines
    assert client.get_run(broken.info.run_id).info.status == "FAILED"
    after = client.get_run(done.info.run_id).info
    assert (after.status, after.end_time) == ("FINISHED", done.info.end_time)


@pytest.mark.slow
def test_a_diverged_member_fails_alone_and_its_population_resumes_and_grows(tmp_path):
    """One member's critic lr makes it diverge: it fails alone, saying why, and is recorded
    as failed (it was "finished", with no final.pt, so no resume could load it). A resume that
    grows the budget trains the healthy member on, to what an uninterrupted run with that
    budget ends with (it used to leave every finished member where it was)."""
    base = [a for a in FAST if not a.startswith("train.total_steps=")]
    pop = "population=[{agent.critic_lr:1.0e30},{}]"
    first = run_cli("train", *base, pop, "train.total_steps=600",
                    f"hydra.run.dir={tmp_path / 'p'}", cwd=tmp_path)  # fmt: skip
    assert first.returncode == 0, first.stderr
    failed = [line for line in first.stdout.splitlines() if "m0-s0: failed, " in line]
    assert len(failed) == 1 and "nan" in failed[0].lower(), first.stdout
    manifest = json.loads((tmp_path / "p" / "population.json").read_text())
    assert [e["state"] for e in manifest["members"]] == ["failed", "finished"]
    assert (
        manifest["members"][0]["reason"]
        and not (tmp_path / "p/m0-s0/checkpoints/final.pt").exists()
    )
    grown = run_cli("train", f"resume={tmp_path / 'p'}", "train.total_steps=1200", cwd=tmp_path)
    assert grown.returncode == 0, grown.stderr
    assert "did not replay" not in grown.stderr and "m0-s0: failed, " in grown.stdout
    whole = run_cli("train", *base, pop, "train.total_steps=1200",
                    f"hydra.run.dir={tmp_path / 'w'}", cwd=tmp_path)  # fmt: skip
    assert whole.returncode == 0, whole.stderr
    got, want = (json.loads((tmp_path / d / "m1-s0/summary.json").read_text()) for d in "pw")
    assert got["total_steps"] == want["total_steps"] == 1200
    keys = ("evals", "episodes", "env_steps", "final_eval_mean", "best_eval_mean")
    assert {k: got[k] for k in keys} == {k: want[k] for k in keys}
    manifest = json.loads((tmp_path / "p" / "population.json").read_text())
    assert [e["state"] for e in manifest["members"]] == ["failed", "finished"]


def _train_members(make_config, root, budgets, compact: bool, batch_sizes=None):
    from tatd3.member import Member
    from tatd3.trainer import Hooks, Trainer

    configs = [
        make_config(
            f"train.max_episodes={n}",
            "train.total_steps=2000",
            f"train.seed={i}",
            "train.eval_every=200",
            "train.checkpoint_every=100000",
            f"agent.batch_size={(batch_sizes or [32] * len(budgets))[i]}",
        )  # fmt: skip
        for i, n in enumerate(budgets)
    ]
    members = [Member(i, c, root / f"m{i}", None, _null()) for i, c in enumerate(configs)]
    trainer = Trainer(members, root, hooks=Hooks(compact=compact))
    trainer.run()
    return trainer, [m.summary for m in members]


@pytest.mark.slow
def test_finished_members_leave_the_stacked_update_with_results_unchanged(make_config, tmp_path):
    """Episode budgets end members at different steps: each leaves the stacked agent when it
    finishes (members, moments and masks shrink), and every member's evaluations and final
    weights equal those of the path that keeps every member in the stack to the end."""
    budgets, sizes = [2, 4, 3], [32, 16, 32]  # Pendulum: 200-step episodes
    full, kept = _train_members(make_config, tmp_path / "full", budgets, False, sizes)
    cut, compacted = _train_members(make_config, tmp_path / "cut", budgets, True, sizes)
    assert full.stacked_history == [(0, 3)]
    assert cut.stacked_history == [(0, 3), (400, 2), (600, 1)]
    assert cut.agent.n_members == 1 and full.agent.n_members == 3
    for a, b in zip(kept, compacted, strict=True):
        assert a["evals"] == b["evals"] and a["total_steps"] == b["total_steps"]
    for i in range(3):
        x = load_state(tmp_path / "full" / f"m{i}" / "checkpoints" / "final.pt")["agent"]
        y = load_state(tmp_path / "cut" / f"m{i}" / "checkpoints" / "final.pt")["agent"]
        for net in ("actor", "critic", "actor_target", "critic_target"):
            for key in x[net]:
                assert torch.equal(x[net][key], y[net][key]), (i, net, key)
