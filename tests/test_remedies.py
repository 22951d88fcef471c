"""The variance-cutting remedies of issue "Walk on every seed", each off by default (with
all of them off the update is TD3's: test_agent's reference test): each changes the update
as its paper says, on hand-made values."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_population import ACT, BASE, OBS, B, member_batch, stacked

from tatd3.agent import TATD3Agent
from tatd3.buffer import FIELDS, ReplayBuffer
from tatd3.command import load_config
from tatd3.errors import UserError
from tatd3.noise import colored_noise

CPU = torch.device("cpu")


def _critic_by_hand(agent: TATD3Agent, x: torch.Tensor, j: int, layer_norm: bool, unit: bool):
    """Critic j of a solo agent, written out: affine, [LayerNorm], ReLU; [h / |h|]; affine."""
    net = agent.critic
    h = x
    for i, layer in enumerate(net.layers[:-1]):
        h = h @ layer.weight[j] + layer.bias[j]
        if layer_norm:
            mu, var = h.mean(-1, keepdim=True), h.var(-1, unbiased=False, keepdim=True)
            h = (h - mu) / torch.sqrt(var + 1e-5) * net.norms[i].weight[j] + net.norms[i].bias[j]
        h = torch.relu(h)
    if unit:
        h = h / h.norm(dim=-1, keepdim=True)
    return h @ net.layers[-1].weight[j] + net.layers[-1].bias[j]


@pytest.mark.parametrize("layer_norm,unit", [(True, False), (False, True), (True, True)])
def test_critic_normalisation_is_the_papers_form_and_its_members_match_solo_agents(
    layer_norm, unit
):
    cfg = dataclasses.replace(BASE, critic_layer_norm=layer_norm, critic_penultimate_norm=unit)
    other = dataclasses.replace(cfg, critic_lr=3e-3, gamma=0.9)
    solos = [TATD3Agent(OBS, ACT, c, CPU, s) for c, s in ((cfg, 0), (other, 5))]
    pop = TATD3Agent(OBS, ACT, [cfg, other], CPU, [0, 5])
    for step in range(4):  # the LayerNorms' scales and shifts learn too
        batches = [member_batch(10 * step + p) for p in range(2)]
        pop.update(stacked(batches))
        for p, solo in enumerate(solos):
            solo.update(stacked([batches[p]]))
    x = torch.randn(9, OBS + ACT, generator=torch.Generator().manual_seed(1))
    for p, solo in enumerate(solos):
        with torch.no_grad():
            got = solo.critic(x)  # (2, 9, 1)
            for j in range(2):
                torch.testing.assert_close(got[j], _critic_by_hand(solo, x, j, layer_norm, unit))
            mine = pop.critic(x[None].expand(2, -1, -1))[2 * p : 2 * p + 2]
        torch.testing.assert_close(mine, got, rtol=1e-5, atol=1e-5)
    if layer_norm:
        assert not torch.equal(
            solos[0].critic.norms[0].weight, torch.ones_like(solos[0].critic.norms[0].weight)
        )


def test_normalisation_off_builds_the_plain_critic_from_the_same_numbers():
    plain = TATD3Agent(OBS, ACT, BASE, CPU, 3)
    normed = TATD3Agent(OBS, ACT, dataclasses.replace(BASE, critic_layer_norm=True), CPU, 3)
    assert plain.critic.norms is None
    for a, b in zip(
        plain.critic.layers.parameters(), normed.critic.layers.parameters(), strict=True
    ):
        assert torch.equal(a, b)  # the LayerNorms draw no random number


def test_critic_dropout_is_droqs_and_its_members_match_solo_agents():
    """agent.critic_dropout (DroQ): each hidden affine output times a keep mask / (1 - p),
    before the LayerNorm, the masks drawn from the member's own generator; acting draws
    none. A population member's updates match a solo agent's with its seed."""
    cfg = dataclasses.replace(BASE, critic_dropout=0.5, critic_layer_norm=True)
    solo = TATD3Agent(OBS, ACT, cfg, CPU, 4)
    batch = stacked([member_batch(3)])
    g = torch.Generator().set_state(solo.noise_generator.get_state())
    _, _, q = solo.critic_loss(batch, torch.zeros(1, B))
    net, h = solo.critic, torch.cat([batch.obs[0], batch.action[0]], dim=-1)
    for i, layer in enumerate(net.layers[:-1]):
        h = h @ layer.weight + layer.bias  # (2, B, hidden): both critics
        h = h * (torch.rand(h.shape, generator=g) >= 0.5) / 0.5
        h = torch.relu(net.norms[i](h))
    expected = (h @ net.layers[-1].weight + net.layers[-1].bias).squeeze(-1)
    torch.testing.assert_close(q[0], expected)
    obs = np.random.default_rng(0).standard_normal((1, 3, OBS)).astype(np.float32)
    state = solo.noise_generator.get_state()
    np.testing.assert_array_equal(solo.policy(obs), solo.policy(obs))
    assert torch.equal(solo.noise_generator.get_state(), state)  # acting drew nothing

    other = dataclasses.replace(cfg, critic_lr=3e-3, gamma=0.9)
    solos = [TATD3Agent(OBS, ACT, c, CPU, s) for c, s in ((cfg, 0), (other, 5))]
    pop = TATD3Agent(OBS, ACT, [cfg, other], CPU, [0, 5])
    for step in range(4):  # two actor steps: the actors' Q draws masks too
        batches = [member_batch(10 * step + p) for p in range(2)]
        pop.update(stacked(batches))
        for p, one in enumerate(solos):
            one.update(stacked([batches[p]]))
    for p, one in enumerate(solos):
        for net in ("actor", "critic"):
            mine = pop.member_state_dict(p)[net]
            for key, value in one.member_state_dict(0)[net].items():
                torch.testing.assert_close(mine[key], value, atol=1e-5, rtol=1e-5)
    plain = TATD3Agent(OBS, ACT, dataclasses.replace(cfg, critic_dropout=0.0), CPU, 0)
    plain.update(stacked([member_batch(0)]))
    assert not torch.equal(plain.critic.layers[0].weight, solos[0].critic.layers[0].weight)


def _episodes_buffer(gamma: float, n: int) -> ReplayBuffer:
    """Rewards 1..5; the episode ends (a termination) at the third transition and again (a
    time limit) at the fifth; a sixth, unfinished episode's first step is the newest."""
    buf = ReplayBuffer(8, 1, 1, 0)
    for t in range(6):
        ended = t in (2, 4)
        buf.add([t], [0.0], t + 1.0, [t + 1], terminated=t == 2, ended=ended)
    buf.set_returns(n, gamma)
    return buf


def _n_step(buf: ReplayBuffer, idx: list[int]) -> dict[str, np.ndarray]:
    out = {
        name: np.zeros((1, len(idx), *getattr(buf, name).shape[1:]), np.float32) for name in FIELDS
    }
    out["discount"] = np.zeros((1, len(idx)), np.float32)
    buf._n_step_into(np.array(idx), out, 0)
    return {k: v[0] for k, v in out.items()}


def test_n_step_returns_stop_at_an_episode_end_and_at_the_newest_step():
    got = _n_step(_episodes_buffer(0.5, 3), [0, 1, 2, 3, 5])
    # from 0: 1 + .5*2 + .25*3, ending at 2's termination; from 1: 2 + .5*3; from 2: 3;
    # from 3: 4 + .5*5, cut by the time limit at 4 (not terminated: it bootstraps); from
    # 5, the newest: its one step.
    np.testing.assert_allclose(got["reward"], [2.75, 3.5, 3.0, 6.5, 6.0])
    np.testing.assert_allclose(got["discount"], [0.125, 0.25, 0.5, 0.25, 0.5])
    np.testing.assert_allclose(got["next_obs"][:, 0], [3, 3, 3, 5, 6])
    np.testing.assert_allclose(got["terminated"], [1, 1, 1, 0, 0])
    np.testing.assert_allclose(got["obs"][:, 0], [0, 1, 2, 3, 5])


def test_n_step_returns_do_not_run_past_the_newest_step_of_a_full_ring():
    buf = ReplayBuffer(4, 1, 1, 0)
    for t in range(5):  # the fifth overwrites the first: pos 1, the newest at 0
        buf.add([t], [0.0], t + 1.0, [t + 1], terminated=False)
    buf.set_returns(3, 0.5)
    got = _n_step(buf, [1, 3, 0])  # rewards 2,3,4 from the oldest; 4,5 then the newest
    np.testing.assert_allclose(got["reward"], [2 + 1.5 + 1.0, 4 + 2.5, 5.0])
    np.testing.assert_allclose(got["discount"], [0.125, 0.25, 0.5])


def test_the_target_bootstraps_with_gamma_to_the_steps_taken():
    agent = TATD3Agent(OBS, ACT, BASE, CPU, 0)
    batch = member_batch(3)
    batch.discount = torch.full_like(batch.reward, 0.5)
    one_step = dataclasses.replace(batch, discount=None)
    state = agent.noise_generator.get_state()
    y_n = agent.critic_target_value(stacked([batch]))
    agent.noise_generator.set_state(state)
    y_1 = agent.critic_target_value(stacked([one_step]))
    # y = r + d (1 - term) min Q': the same min Q' under discount 0.5 as under gamma 0.99.
    live = 1 - batch.terminated
    q = (y_1[0] - batch.reward) / (BASE.gamma * live).clamp(min=1e-9)
    torch.testing.assert_close(
        y_n[0], batch.reward + 0.5 * live * q * (live > 0), rtol=1e-5, atol=1e-5
    )


def test_pink_noise_has_a_1_over_f_spectrum_and_unit_variance():
    rng = np.random.default_rng(0)
    steps = 2048
    for beta, slope_wanted in ((1.0, -1.0), (0.0, 0.0), (2.0, -2.0)):
        x = colored_noise(beta, steps, 64, rng)
        assert x.shape == (steps, 64)
        np.testing.assert_allclose(x.mean(0), 0.0, atol=1e-5)
        np.testing.assert_allclose(x.std(0), 1.0, rtol=1e-4)
        power = (np.abs(np.fft.rfft(x, axis=0)) ** 2).mean(1)[1:]
        freqs = np.fft.rfftfreq(steps)[1:]
        slope = np.polyfit(np.log(freqs), np.log(power), 1)[0]
        assert abs(slope - slope_wanted) < 0.1, (beta, slope)
    # Pink noise stays on one side longer than white noise: its lag-1 correlation.
    pink, white = colored_noise(1.0, steps, 64, rng), colored_noise(0.0, steps, 64, rng)
    lag1 = lambda x: float((x[1:] * x[:-1]).mean())  # noqa: E731
    assert lag1(pink) > 0.5 > 0.1 > abs(lag1(white))


def test_a_pink_member_explores_with_its_episode_s_sequence(make_config, tmp_path):
    from tatd3.logger import NullLogger
    from tatd3.member import Member

    cfg = make_config("agent.noise_type=pink", "agent.exploration_noise=0.3")
    member = Member(0, cfg, tmp_path / "m", None, NullLogger())
    member.reset_env()
    seq = member.noise_sequence
    assert seq.shape == (200, member.act_dim)  # Pendulum's 200-step limit
    for _ in range(3):
        np.testing.assert_allclose(member.behaviour_noise(0.3), 0.3 * seq[member.ep_len])
        member.ep_len += 1
    member.reset_env()
    assert not np.array_equal(member.noise_sequence, seq)  # a new episode, a new sequence


def test_an_unknown_noise_type_is_refused_in_one_line():
    with pytest.raises(UserError, match="agent.noise_type"):
        load_config(["agent.noise_type=brown"])
    with pytest.raises(UserError, match="agent.n_step"):
        load_config(["agent.n_step=0"])
    with pytest.raises(UserError, match=r"agent.critic_dropout.*\[0, 1\)"):
        load_config(["agent.critic_dropout=1.0"])


def test_fp32_heads_compute_each_output_layer_in_fp32_on_the_bf16_body():
    """agent.precision=bf16_fp32_heads: the hidden layers in bf16 (autocast), the output
    layer in fp32 on their features cast up, so Q values leave bf16's 8-bit grid."""
    heads = TATD3Agent(OBS, ACT, dataclasses.replace(BASE, precision="bf16_fp32_heads"), CPU, 0)
    plain = TATD3Agent(OBS, ACT, dataclasses.replace(BASE, precision="bf16"), CPU, 0)
    x = torch.randn(9, OBS + ACT, generator=torch.Generator().manual_seed(2))
    net = heads.critic
    with torch.no_grad(), heads._autocast():
        h = x
        for layer in net.layers[:-1]:
            h = torch.relu(layer(h))
        assert h.dtype == torch.bfloat16  # the body is bf16's
        got = net(x)
        q16 = plain.critic(x)
    last = net.layers[-1]
    with torch.no_grad():
        expected = torch.baddbmm(last.bias, h.float(), last.weight)
    assert got.dtype == torch.float32 and torch.equal(got, expected)
    assert q16.dtype == torch.bfloat16  # plain bf16: the output on bf16's grid
    assert not torch.equal(got.to(torch.bfloat16).float(), got)  # the fp32 head's is not
    for p, q in zip(heads.critic.parameters(), plain.critic.parameters(), strict=True):
        assert torch.equal(p, q)  # the same weights from the same seed: only the head's math
    batch = stacked([member_batch(0)])
    assert heads.update(batch) is False and torch.isfinite(heads.last_critic_loss).all()


def test_learning_starts_after_its_episodes_where_they_come_before_its_steps(tmp_path):
    """train.learning_starts_episodes=2 on Pendulum (200-step episodes), learning_starts far
    beyond the budget: random actions for the first 2 episodes only, then one update a step."""
    from conftest import FAST, run_cli

    from tatd3.run import load_state

    args = [*FAST, "train.learning_starts=100000", "train.total_steps=600"]
    for name, cap, updates in (("capped", ["train.learning_starts_episodes=2"], 200),
                               ("steps", [], 0)):  # fmt: skip
        run_dir = tmp_path / name
        out = run_cli("train", *args, *cap, f"hydra.run.dir={run_dir}", cwd=tmp_path)
        assert out.returncode == 0, out.stderr
        state = load_state(run_dir / "checkpoints" / "final.pt")
        assert state["agent"]["updates"] == updates
