"""The update, checked against docs/design.md and against a plain TD3 written from the paper."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch
from torch import nn

from tatd3.agent import TATD3Agent
from tatd3.buffer import Batch
from tatd3.config import AgentConfig

OBS, ACT, B = 5, 2, 16


def make_agent(**kw) -> TATD3Agent:
    cfg = dataclasses.replace(AgentConfig(hidden_sizes=[16, 16]), **kw)
    return TATD3Agent(OBS, ACT, cfg, torch.device("cpu"), seed=0)


def one_member(batch: Batch) -> Batch:
    """A plain ``(B, ...)`` batch as the agent takes it: one member's, ``(1, B, ...)``."""
    return Batch(**{k: v[None] for k, v in dataclasses.asdict(batch).items() if v is not None})


def make_batch(terminated=None, seed=1) -> Batch:
    g = torch.Generator().manual_seed(seed)
    term = torch.zeros(B) if terminated is None else terminated
    return Batch(
        obs=torch.randn(B, OBS, generator=g),
        action=torch.rand(B, ACT, generator=g) * 2 - 1,
        reward=torch.randn(B, generator=g),
        next_obs=torch.randn(B, OBS, generator=g),
        terminated=term,
    )


def test_shapes():
    agent = make_agent(n_actors=3)
    batch = make_batch()
    assert agent.actor(batch.obs).shape == (3, B, ACT)
    assert agent.critic(torch.cat([batch.obs, batch.action], -1)).shape == (2, B, 1)
    assert agent.critic_target_value(one_member(batch)).shape == (1, B)
    assert agent.policy(batch.obs.numpy()[None]).shape == (1, B, ACT)
    for _ in range(2):
        agent.update(one_member(batch))
    assert agent.updates == 2
    assert agent.last_critic_loss.shape == agent.last_actor_loss.shape == (1,)
    assert torch.isfinite(torch.cat([agent.last_critic_loss, agent.last_actor_loss])).all()


def test_ensemble_members_are_independent_mlps():
    agent = make_agent(n_actors=2)
    x = torch.randn(B, OBS)
    out = agent.actor(x)
    for k in range(2):
        h = x
        for i, layer in enumerate(agent.actor.layers):
            h = h @ layer.weight[k] + layer.bias[k]
            h = torch.relu(h) if i < len(agent.actor.layers) - 1 else torch.tanh(h)
        torch.testing.assert_close(out[k], h)


def test_targets_and_actors_unchanged_between_delayed_steps():
    agent = make_agent(policy_delay=3)
    batch = one_member(make_batch())
    actor0 = copy.deepcopy(agent.actor.state_dict())
    targets0 = copy.deepcopy((agent.actor_target.state_dict(), agent.critic_target.state_dict()))
    critic0 = copy.deepcopy(agent.critic.state_dict())
    assert agent.update(batch) is False and agent.update(batch) is False
    for key, value in agent.actor.state_dict().items():
        torch.testing.assert_close(value, actor0[key])
    for sd, sd0 in zip(
        (agent.actor_target.state_dict(), agent.critic_target.state_dict()), targets0
    ):
        for key, value in sd.items():
            torch.testing.assert_close(value, sd0[key])
    assert any(not torch.equal(v, critic0[k]) for k, v in agent.critic.state_dict().items())
    assert agent.update(batch) is True  # third call: actor step and Polyak update
    assert any(not torch.equal(v, actor0[k]) for k, v in agent.actor.state_dict().items())
    moved = agent.critic_target.state_dict()
    assert any(not torch.equal(moved[k], targets0[1][k]) for k in moved)


def test_target_uses_min_over_critics_and_mean_over_actors():
    agent = make_agent(n_actors=3, policy_noise=0.0)
    batch = make_batch()
    y = agent.critic_target_value(one_member(batch))[0]
    with torch.no_grad():
        a_next = agent.actor_target(batch.next_obs).mean(0).clamp(-1, 1)
        q = agent.critic_target(torch.cat([batch.next_obs, a_next], -1)).squeeze(-1)
        expected = batch.reward + 0.99 * torch.minimum(q[0], q[1])
    torch.testing.assert_close(y, expected)
    assert not torch.allclose(q[0], q[1])  # the min actually chooses


def test_truncation_bootstraps_termination_does_not():
    agent = make_agent(policy_noise=0.0)
    batch = make_batch()
    # A time limit is stored as not terminated.
    y_truncated = agent.critic_target_value(one_member(batch))[0]
    batch_term = dataclasses.replace(batch, terminated=torch.ones(B))
    y_terminal = agent.critic_target_value(one_member(batch_term))[0]
    torch.testing.assert_close(y_terminal, batch.reward)
    assert not torch.allclose(y_truncated, batch.reward)


# ---------------------------------------------------------------- plain TD3 reference
def to_sequential(ensemble, k: int, out_act: nn.Module | None) -> nn.Sequential:
    """Copy member k of an ensemble into an nn.Linear stack (Linear weight = W_k^T)."""
    mods = []
    for i, layer in enumerate(ensemble.layers):
        lin = nn.Linear(layer.weight.shape[1], layer.weight.shape[2])
        with torch.no_grad():
            lin.weight.copy_(layer.weight[k].T)
            lin.bias.copy_(layer.bias[k, 0])
        mods.append(lin)
        if i < len(ensemble.layers) - 1:
            mods.append(nn.ReLU())
    if out_act is not None:
        mods.append(out_act)
    return nn.Sequential(*mods)


def td3_reference_update(agent: TATD3Agent, batch: Batch, noise: torch.Tensor, cfg: AgentConfig):
    """One TD3 update (Fujimoto et al. 2018, sfujim/TD3) with policy_delay=1."""
    actor = to_sequential(agent.actor, 0, nn.Tanh())
    actor_t = to_sequential(agent.actor_target, 0, nn.Tanh())
    q1, q2 = (to_sequential(agent.critic, j, None) for j in (0, 1))
    q1_t, q2_t = (to_sequential(agent.critic_target, j, None) for j in (0, 1))
    actor_opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr)
    critic_opt = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=cfg.critic_lr)
    with torch.no_grad():
        smoothed = (noise * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
        next_action = (actor_t(batch.next_obs) + smoothed).clamp(-1, 1)
        sa_next = torch.cat([batch.next_obs, next_action], 1)
        target_q = torch.min(q1_t(sa_next), q2_t(sa_next)).squeeze(-1)
        target_q = batch.reward + cfg.gamma * (1 - batch.terminated) * target_q
    sa = torch.cat([batch.obs, batch.action], 1)
    critic_loss = nn.functional.mse_loss(q1(sa).squeeze(-1), target_q) + nn.functional.mse_loss(
        q2(sa).squeeze(-1), target_q
    )
    critic_opt.zero_grad()
    critic_loss.backward()
    critic_opt.step()
    actor_loss = -q1(torch.cat([batch.obs, actor(batch.obs)], 1)).mean()
    actor_opt.zero_grad()
    actor_loss.backward()
    actor_opt.step()
    with torch.no_grad():
        for net, tgt in ((actor, actor_t), (q1, q1_t), (q2, q2_t)):
            for p, tp in zip(net.parameters(), tgt.parameters()):
                tp.mul_(1 - cfg.tau).add_(cfg.tau * p)
    return critic_loss, actor_loss, actor, actor_t, q1, q2, q1_t


@pytest.mark.parametrize("terminated", [None, torch.tensor([1.0, 0.0] * (B // 2))])
def test_single_actor_q1_is_exactly_td3(terminated):
    agent = make_agent(n_actors=1, actor_q="q1", policy_delay=1)
    batch = make_batch(terminated)
    noise = torch.randn(batch.action.shape, generator=agent.noise_generator.clone_state())
    ref = td3_reference_update(agent, batch, noise, agent.cfg)
    critic_loss_ref, actor_loss_ref, actor, actor_t, q1, q2, q1_t = ref
    assert agent.update(one_member(batch)) is True
    torch.testing.assert_close(agent.last_critic_loss[0], critic_loss_ref.detach())
    torch.testing.assert_close(agent.last_actor_loss[0], actor_loss_ref.detach())
    for mine, theirs in (
        (to_sequential(agent.actor, 0, nn.Tanh()), actor),
        (to_sequential(agent.actor_target, 0, nn.Tanh()), actor_t),
        (to_sequential(agent.critic, 0, None), q1),
        (to_sequential(agent.critic, 1, None), q2),
        (to_sequential(agent.critic_target, 0, None), q1_t),
    ):
        for p, q in zip(mine.parameters(), theirs.parameters()):
            torch.testing.assert_close(p, q, atol=1e-6, rtol=1e-5)


def test_actor_q_min_trains_each_actor_through_min_q():
    agent = make_agent(n_actors=2, actor_q="min")
    obs = make_batch().obs
    loss, _ = agent.actor_loss(obs[None])
    with torch.no_grad():
        expected = 0.0
        for k in range(2):
            a = agent.actor(obs)[k]
            q = agent.critic(torch.cat([obs, a], -1)).squeeze(-1)
            expected = expected - torch.minimum(q[0], q[1]).mean()
    torch.testing.assert_close(loss, expected)


def test_best_q_selection_picks_actor_with_larger_min_q():
    agent = make_agent(n_actors=3, action_selection="best_q")
    obs = make_batch().obs
    chosen = torch.as_tensor(agent.policy(obs.numpy()[None])[0])
    with torch.no_grad():
        actions = agent.actor(obs)
        qs = torch.stack(
            [agent.critic(torch.cat([obs, actions[k]], -1)).squeeze(-1).amin(0) for k in range(3)]
        )
        best = qs.argmax(0)
        expected = actions[best, torch.arange(B)]
    torch.testing.assert_close(chosen, expected)


def test_state_dict_round_trip_continues_identically():
    a, b = make_agent(), make_agent()
    batch = one_member(make_batch())
    a.update(batch)
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    a.update(batch), b.update(batch)
    for (k, va), vb in zip(a.actor.state_dict().items(), b.actor.state_dict().values()):
        assert torch.equal(va, vb), k


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_solo_adam_is_torch_fused_adam_bit_for_bit_and_shares_its_checkpoints(dtype):
    from tatd3.optim import SoloAdam

    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(5, 16), nn.ReLU(), nn.Linear(16, 2)).to(dtype)
    nets = [copy.deepcopy(net) for _ in range(4)]
    ours, theirs = (
        SoloAdam(nets[0].parameters(), lr=3e-3),
        torch.optim.Adam(nets[1].parameters(), lr=3e-3, fused=True),
    )

    def steps(pairs, n, lr=None):
        for _ in range(n):
            x = torch.randn(8, 5).to(dtype)
            for model, opt in pairs:
                if lr is not None:
                    opt.param_groups[0]["lr"] = lr
                opt.zero_grad(set_to_none=True)
                model(x).square().mean().backward()
                opt.step()

    def same(a, b):
        return all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters(), strict=True))

    steps([(nets[0], ours), (nets[1], theirs)], 30)
    steps([(nets[0], ours), (nets[1], theirs)], 5, lr=1e-4)  # a schedule's change of lr
    assert same(nets[0], nets[1]) and not same(nets[0], net)
    mine, torchs = ours.state_dict(), theirs.state_dict()
    assert mine["param_groups"] == torchs["param_groups"]
    assert mine["state"].keys() == torchs["state"].keys()
    for i, values in torchs["state"].items():
        assert {k: (v.dtype, v.device) for k, v in values.items()} == {
            k: (v.dtype, v.device) for k, v in mine["state"][i].items()
        }
        assert all(torch.equal(v, mine["state"][i][k]) for k, v in values.items())
    # Each one's checkpoint into the other kind, on fresh copies, then on in step.
    nets[2].load_state_dict(nets[1].state_dict())
    nets[3].load_state_dict(nets[0].state_dict())
    ours2, theirs2 = (
        SoloAdam(nets[2].parameters(), lr=1.0),
        torch.optim.Adam(nets[3].parameters(), lr=1.0, fused=True),
    )
    ours2.load_state_dict(copy.deepcopy(torchs))
    theirs2.load_state_dict(copy.deepcopy(mine))
    assert ours2.param_groups[0]["lr"] == 1e-4
    steps([(nets[0], ours), (nets[1], theirs), (nets[2], ours2), (nets[3], theirs2)], 10)
    assert all(same(nets[0], other) for other in nets[1:])
    with pytest.raises(ValueError, match="one param group"):
        ours2.load_state_dict({"state": {}, "param_groups": []})


def test_bf16_weight_copies_follow_every_change_of_the_weights():
    # The bf16 copies are made once per change of the weights (an optimizer step, a Polyak
    # step, a load): after each, the agent acts and bootstraps as a fresh agent holding the
    # same state does, whose copies are new.
    agent, other = make_agent(precision="bf16"), make_agent(precision="bf16")
    batch = one_member(make_batch())
    obs = batch.obs.numpy()[None]
    before = agent.policy(obs)  # its copies now exist
    for _ in range(2):  # a critic step, then an actor step and a Polyak update
        agent.update(batch)
    fresh = make_agent(precision="bf16")
    fresh.load_state_dict(copy.deepcopy(agent.state_dict()))
    assert not (agent.policy(obs) == before).all()
    assert (agent.policy(obs) == fresh.policy(obs)).all()
    torch.testing.assert_close(
        agent.critic_target_value(batch), fresh.critic_target_value(batch), rtol=0, atol=0
    )
    agent.load_state_dict(copy.deepcopy(other.state_dict()))  # a load changes them too
    assert (agent.policy(obs) == other.policy(obs)).all()
