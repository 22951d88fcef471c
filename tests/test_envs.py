"""tatd3.envs and tatd3.schedules: action bounds, reward shaping, action repeat, bad ids;
noise and lr schedules; evaluation seeds."""

from __future__ import annotations

import numpy as np
import pytest

from tatd3.config import EnvConfig
from tatd3.envs import BIPEDAL_FALL_REWARD, make_env
from tatd3.errors import UserError
from tatd3.schedules import exploration_noise, lr_factor


def test_actions_are_rescaled_to_env_bounds():
    env = make_env(EnvConfig(id="Pendulum-v1"))
    assert np.allclose(env.action_space.low, -1) and np.allclose(env.action_space.high, 1)
    assert np.allclose(env.unwrapped.action_space.high, 2.0)
    env.reset(seed=0)
    env.step(np.array([1.0], dtype=np.float32))
    assert env.unwrapped.last_u == pytest.approx(2.0)


def run_until_fall(cfg: EnvConfig):
    env = make_env(cfg)
    env.reset(seed=0)
    shaped, raw = [], []
    for _ in range(2000):  # a walker pushing one leg hard falls quickly
        _, r, term, trunc, info = env.step(np.array([1, 1, -1, -1], dtype=np.float32))
        shaped.append(r)
        raw.append(info["raw_reward"])
        if term or trunc:
            break
    env.close()
    return shaped, raw, term


def test_fall_penalty_and_scale_change_learning_reward_not_raw_reward():
    shaped0, raw0, term = run_until_fall(EnvConfig())
    assert term and raw0[-1] == BIPEDAL_FALL_REWARD and shaped0 == raw0
    shaped, raw, _ = run_until_fall(EnvConfig(fall_penalty=-10.0, reward_scale=0.5))
    assert raw == raw0  # original returns are untouched
    assert shaped[-1] == pytest.approx(-5.0)
    np.testing.assert_allclose(shaped[:-1], np.array(raw0[:-1]) * 0.5, rtol=1e-6)


def test_action_repeat_sums_rewards_of_repeated_steps():
    plain = make_env(EnvConfig(id="Pendulum-v1"))
    rep = make_env(EnvConfig(id="Pendulum-v1", action_repeat=3))
    plain.reset(seed=5), rep.reset(seed=5)
    a = np.array([0.3], dtype=np.float32)
    total = sum(plain.step(a)[1] for _ in range(3))
    obs_plain = plain.unwrapped.state.copy()
    _, r, *_, info = rep.step(a)
    assert r == pytest.approx(total) and info["raw_reward"] == pytest.approx(total)
    np.testing.assert_allclose(rep.unwrapped.state, obs_plain)


def test_bad_env_ids_are_one_line_user_errors():
    with pytest.raises(UserError, match="NoSuchEnv-v0"):
        make_env(EnvConfig(id="NoSuchEnv-v0"))
    with pytest.raises(UserError, match="Discrete action space"):
        make_env(EnvConfig(id="CartPole-v1"))


def test_schedules():
    assert exploration_noise("constant", 0.3, 0.0, 100, 50) == 0.3
    assert exploration_noise("linear", 0.3, 0.1, 100, 50) == pytest.approx(0.2)
    assert exploration_noise("linear", 0.3, 0.1, 100, 500) == pytest.approx(0.1)
    assert exploration_noise("exponential", 0.4, 0.1, 100, 50) == pytest.approx(0.2)
    assert lr_factor("constant", 5, 10) == 1.0
    assert lr_factor("linear", 5, 10) == pytest.approx(0.5)
    assert lr_factor("cosine", 0, 10) == pytest.approx(1.0)
    assert lr_factor("cosine", 5, 10) == pytest.approx(0.5)
    assert lr_factor("cosine", 10, 10) == pytest.approx(0.0)


def test_evaluation_seeds_each_episode_whatever_the_number_of_envs():
    from tatd3.evaluation import evaluate_policy

    rng = np.random.default_rng(0)
    weights = rng.normal(size=(3, 1)).astype(np.float32)

    def policy(obs):
        return np.tanh(obs @ weights)

    cfg = EnvConfig(id="Pendulum-v1")
    a = evaluate_policy(policy, cfg, episodes=7, seed=5, n_envs=3)
    b = evaluate_policy(policy, cfg, episodes=7, seed=5, n_envs=7)
    c = evaluate_policy(policy, cfg, episodes=7, seed=6, n_envs=3)
    np.testing.assert_allclose(a["returns"], b["returns"], rtol=1e-5)
    assert a["episodes"] == 7 and a["steps"] == 7 * 200
    assert not np.allclose(a["returns"], c["returns"])
    assert a["mean"] == pytest.approx(np.mean(a["returns"]))
