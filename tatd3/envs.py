"""Environment factory and the reward-shaping options the seed paper asks for."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import RescaleAction

from tatd3.config import EnvConfig
from tatd3.errors import UserError

# BipedalWalker gives exactly this reward on the step it falls (or walks off the left edge).
BIPEDAL_FALL_REWARD = -100.0


class RewardShaping(gym.Wrapper):
    """Action repeat, fall penalty and reward scale for learning.

    ``info["raw_reward"]`` always carries the environment's original reward (summed over
    repeats), so logged returns are the original ones whatever the shaping, and
    ``info["frames"]`` the number of environment steps this agent step took.
    """

    def __init__(self, env: gym.Env, fall_penalty=None, reward_scale=1.0, action_repeat=1):
        super().__init__(env)
        self.fall_penalty = fall_penalty
        self.reward_scale = reward_scale
        self.action_repeat = action_repeat

    def step(self, action):
        raw_total, shaped_total, frames = 0.0, 0.0, 0
        for _ in range(self.action_repeat):
            frames += 1
            obs, reward, terminated, truncated, info = self.env.step(action)
            raw_total += float(reward)
            shaped = float(reward)
            if self.fall_penalty is not None and terminated and reward == BIPEDAL_FALL_REWARD:
                shaped = float(self.fall_penalty)
            shaped_total += shaped * self.reward_scale
            if terminated or truncated:
                break
        info = dict(info)
        info["raw_reward"] = raw_total
        info["frames"] = frames
        return obs, shaped_total, terminated, truncated, info


class FreshBox2DWorld(gym.Wrapper):
    """Each episode in a new Box2D world, so that an episode depends only on its reset's RNG
    and its actions.

    gymnasium's Box2D envs (BipedalWalker, LunarLander) make one ``b2World`` in ``__init__``
    and reuse it for every episode. Box2D's solver order follows the world's history (its
    broad-phase tree and proxy ids), so the same reset and actions in a world that has run
    other episodes drift apart within a few dozen steps. That broke two things: a resumed
    population rebuilds each member's episode in progress by replaying its actions in a new
    env, and drifted (a replay could fall where the original had not); and an evaluation
    episode's return depended on the episodes before it.
    """

    def reset(self, **kwargs):
        import Box2D

        u = self.env.unwrapped
        u._destroy()  # its bodies belong to the old world
        u.world = Box2D.b2World(gravity=u.world.gravity)
        return self.env.reset(**kwargs)


def _is_box2d(env: gym.Env) -> bool:
    world = getattr(env.unwrapped, "world", None)
    return type(world).__name__ == "b2World" and hasattr(env.unwrapped, "_destroy")


def check_env_id(env_id: str) -> None:
    """Fail with one line unless ``env_id`` is a registered env with Box spaces."""
    env = make_env(EnvConfig(id=env_id))
    env.close()


def make_env(cfg: EnvConfig, shaping: bool = True, render_mode: str | None = None) -> gym.Env:
    """Build ``cfg.id`` with actions rescaled to [-1, 1] and the reward options applied.

    ``shaping=False`` keeps the original reward (evaluation) but the same action repeat;
    callers use its reward, which is then the original one.
    """
    try:
        env = gym.make(cfg.id, render_mode=render_mode)
    except gym.error.Error as exc:
        known = ", ".join(
            k for k in ("BipedalWalker-v3", "BipedalWalkerHardcore-v3", "Pendulum-v1")
        )
        raise UserError(
            f"env.id={cfg.id!r} is not a registered gymnasium environment "
            f"({type(exc).__name__}); try e.g. {known}"
        ) from None
    except ImportError as exc:
        raise UserError(f"env.id={cfg.id!r} needs a missing package: {exc}") from None
    for name, space in (("action", env.action_space), ("observation", env.observation_space)):
        if not isinstance(space, gym.spaces.Box):
            env.close()
            raise UserError(
                f"env.id={cfg.id!r} has a {type(space).__name__} {name} space; "
                "TATD3 needs Box (continuous) observation and action spaces"
            )
    low, high = env.action_space.low, env.action_space.high
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        env.close()
        raise UserError(f"env.id={cfg.id!r} has unbounded actions; TATD3 needs finite bounds")
    if _is_box2d(env):
        env = FreshBox2DWorld(env)
    if not (np.allclose(low, -1.0) and np.allclose(high, 1.0)):
        ones = np.ones(env.action_space.shape, dtype=np.float32)
        env = RescaleAction(env, -ones, ones)
    if shaping:
        return RewardShaping(env, cfg.fall_penalty, cfg.reward_scale, cfg.action_repeat)
    if cfg.action_repeat == 1:
        return env  # unshaped and unrepeated: the reward already is the original one
    return RewardShaping(env, None, 1.0, cfg.action_repeat)
