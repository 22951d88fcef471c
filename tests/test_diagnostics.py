"""The fall diagnostics (tatd3.diagnostics): what they measure, on hand-made values and
against a solo agent, and that measuring them changes no number of a run."""

from __future__ import annotations

import numpy as np
import torch
from test_population import ACT, MEMBERS, OBS, SEEDS, member_batch, stacked

from tatd3.agent import TATD3Agent
from tatd3.diagnostics import episode_signals, returns_to_go

CPU = torch.device("cpu")


def test_returns_to_go_discount_what_followed_each_step():
    # G_2 = 3, G_1 = 2 + 0.5 * 3, G_0 = 1 + 0.5 * 3.5
    np.testing.assert_allclose(returns_to_go(np.array([1.0, 2.0, 3.0]), 0.5), [2.75, 3.5, 3.0])
    np.testing.assert_allclose(returns_to_go(np.array([-10.0]), 0.99), [-10.0])


def _updated(diagnose: bool, steps: int = 4) -> tuple[TATD3Agent, list[TATD3Agent]]:
    """A population of MEMBERS and its solo agents after ``steps`` updates on the same batches."""
    pop = TATD3Agent(OBS, ACT, MEMBERS, CPU, SEEDS)
    solos = [TATD3Agent(OBS, ACT, c, CPU, s) for c, s in zip(MEMBERS, SEEDS, strict=True)]
    for agent in (pop, *solos):
        agent.diagnose = diagnose
    for step in range(steps):
        batches = [member_batch(100 * step + p) for p in range(len(MEMBERS))]
        pop.update(stacked(batches))
        for p, solo in enumerate(solos):
            solo.update(stacked([batches[p]]))
    return pop, solos


def _norm(module: torch.nn.Module) -> torch.Tensor:
    return torch.sqrt(sum(p.grad.square().sum() for p in module.parameters()))


def test_gradient_norms_are_each_member_s_own_as_a_solo_agent_measures_them():
    pop, solos = _updated(diagnose=True)  # policy_delay 2: the 4th update steps the actors
    for p, solo in enumerate(solos):
        # The solo agent's: the norm of the gradients its last steps took.
        torch.testing.assert_close(solo.last_critic_grad[0], _norm(solo.critic))
        torch.testing.assert_close(solo.last_actor_grad[0], _norm(solo.actor))
        torch.testing.assert_close(
            pop.last_critic_grad[p], solo.last_critic_grad[0], rtol=1e-4, atol=1e-6
        )
        torch.testing.assert_close(
            pop.last_actor_grad[p], solo.last_actor_grad[0], rtol=1e-4, atol=1e-6
        )
        assert solo.last_critic_grad[0] > 0 and solo.last_actor_grad[0] > 0


def test_measuring_changes_no_weight_and_is_off_unless_asked():
    on, _ = _updated(diagnose=True)
    off, _ = _updated(diagnose=False)
    for name in ("actor", "critic", "actor_target", "critic_target"):
        for a, b in zip(
            getattr(on, name).parameters(), getattr(off, name).parameters(), strict=True
        ):
            assert torch.equal(a, b), name
    assert not off.last_critic_grad.any() and not off.last_actor_grad.any()


def test_episode_signals_are_the_member_s_critic_and_actors_on_its_episode():
    pop, solos = _updated(diagnose=False)
    g = torch.Generator().manual_seed(3)
    obs, action = torch.randn(7, OBS, generator=g), torch.rand(7, ACT, generator=g) * 2 - 1
    reward = np.linspace(-1.0, 1.0, 7)
    for p, solo in enumerate(solos):
        with torch.no_grad():
            x = torch.cat([obs, action], -1)
            q = torch.minimum(solo.critic(x)[0], solo.critic(x)[1]).squeeze(-1)
            mu = solo.actor(obs)  # (K, T, A)
        got = episode_signals(pop, p, obs.numpy(), action.numpy(), reward, 0.9)
        seen = returns_to_go(reward, 0.9).mean()
        np.testing.assert_allclose(got["diag/q_estimate"], float(q.mean()), rtol=1e-5)
        np.testing.assert_allclose(got["diag/return_seen"], seen)
        np.testing.assert_allclose(got["diag/q_bias"], float(q.mean()) - seen, rtol=1e-5, atol=1e-6)
        saturated = float((mu.abs() >= 0.99).float().mean())
        assert got["diag/action_saturation"] == saturated
        alone = episode_signals(solo, 0, obs.numpy(), action.numpy(), reward, 0.9)
        for key, value in alone.items():
            np.testing.assert_allclose(got[key], value, rtol=1e-4, atol=1e-6, err_msg=key)
