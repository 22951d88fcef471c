"""Deterministic evaluation on a vector of environments with batched inference."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from tatd3.config import EnvConfig
from tatd3.envs import make_env
from tatd3.run import SOLVED_THRESHOLD, load_state

MAX_EVAL_ENVS = 10


def evaluate_policy(
    policy: Callable[[np.ndarray], np.ndarray],
    env_cfg: EnvConfig,
    episodes: int,
    seed: int,
    n_envs: int | None = None,
) -> dict:
    """Run ``episodes`` episodes of ``policy`` and return their original returns.

    Episode ``k`` is seeded ``seed + k`` and runs on whichever of up to ``MAX_EVAL_ENVS``
    environments is free next; actions for all running episodes come from one batched
    policy call. The result depends only on the seed and the policy, not on ``n_envs``.
    """
    n_envs = max(1, min(n_envs or MAX_EVAL_ENVS, episodes))
    # Evaluation envs are unshaped: the reward is the environment's original one.
    envs = [make_env(env_cfg, False) for _ in range(n_envs)]
    try:
        returns, steps = _run(envs, policy, episodes, seed)
    finally:
        for env in envs:
            env.close()
    return {**summarize(returns), "steps": steps}


def _run(envs: list, policy, episodes: int, seed: int) -> tuple[list[float], int]:
    # Only envs with an episode to run are stepped: once fewer than len(envs) episodes are
    # left, the idle ones cost nothing. The policy always sees len(envs) rows (idle rows
    # hold their last observation), so its batch shape, and its numerics, never change.
    obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)])
    episode_of = list(range(len(envs)))  # the episode each env runs, -1 once none is left
    next_episode = len(envs)
    running = [0.0] * len(envs)
    lengths = [0] * len(envs)
    returns: dict[int, float] = {}
    counted_steps = 0
    while len(returns) < episodes:
        actions = policy(obs)
        for i, env in enumerate(envs):
            if episode_of[i] < 0:
                continue
            obs[i], reward, terminated, truncated, _ = env.step(actions[i])
            running[i] += float(reward)
            lengths[i] += 1
            if terminated or truncated:
                returns[episode_of[i]] = running[i]
                counted_steps += lengths[i]
                running[i], lengths[i] = 0.0, 0
                if next_episode < episodes:
                    episode_of[i] = next_episode
                    obs[i] = env.reset(seed=seed + next_episode)[0]
                    next_episode += 1
                else:
                    episode_of[i] = -1
    return [returns[k] for k in range(episodes)], counted_steps


def summarize(returns: list[float]) -> dict:
    """mean, std, min, max, episodes and whether the mean meets the 300 'solved' bar."""
    arr = np.asarray(returns, dtype=np.float64)
    mean = float(arr.mean())
    return {
        "mean": mean,
        "std": float(arr.std()),
        "min": float(arr.min()),
        "max": float(arr.max()),
        "episodes": len(returns),
        "solved": bool(mean >= SOLVED_THRESHOLD),
        "returns": [float(r) for r in arr],
    }


def agent_from_checkpoint(state: dict, device: str = "cpu"):
    """A :class:`TATD3Agent` holding a checkpoint's policy (full or policy-only file)."""
    from tatd3.agent import TATD3Agent, resolve_device
    from tatd3.config import from_dict

    config = from_dict(state["config"])
    agent = TATD3Agent(
        int(state["obs_dim"]),
        int(state["act_dim"]),
        config.agent,
        resolve_device(device),
        0,
        optimizers=False,
    )
    weights = state["agent"] if state.get("kind") == "full" else state
    agent.actor.load_state_dict(weights["actor"])
    if "critic" in weights:
        agent.critic.load_state_dict(weights["critic"])
    return agent, config


def record_video(policy, env_cfg: EnvConfig, path: Path, seed: int, fps: int = 50) -> Path:
    """Render one deterministic episode headless and write it as a GIF (or MP4 by suffix)."""
    import os

    import imageio.v2 as imageio

    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # headless rendering
    # Repeat actions here rather than in the env, so that every frame is rendered.
    repeat = env_cfg.action_repeat
    env = make_env(replace(env_cfg, action_repeat=1), shaping=False, render_mode="rgb_array")
    frames = []
    try:
        obs, _ = env.reset(seed=seed)
        done, t = False, 0
        while not done:
            frames.append(env.render()[::2, ::2])  # half resolution keeps the GIF small
            if t % repeat == 0:
                action = policy(obs[None])[0]
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
            t += 1
    finally:
        env.close()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    # Keep every 2nd frame: half the size, still smooth at 25 fps.
    imageio.mimsave(tmp, frames[::2], duration=1000 * 2 / fps, loop=0)
    tmp.replace(path)
    return path


def evaluate_checkpoint(
    path: Path, episodes: int, seed: int, video: bool = False, threads: int = 1
) -> dict:
    """``tatd3 evaluate``: deterministic evaluation of a checkpoint, written to ``eval.json``."""
    import torch

    from tatd3.checkpoint import write_json
    from tatd3.process import default_threads

    torch.set_num_threads(threads or default_threads())
    state = load_state(path)
    agent, config = agent_from_checkpoint(state)
    result = evaluate_policy(agent.member_policy(0), config.env, episodes, seed)
    result = {"env_id": config.env.id, "checkpoint": str(path), "seed": seed, **result}
    out = Path(path).parent / "eval.json"
    if video:
        result["video"] = str(
            record_video(agent.member_policy(0), config.env, out.with_name("eval.gif"), seed)
        )
    write_json(out, result)
    result["eval_json"] = str(out)
    return result
