"""The contenders of ``tatd3 bench``: our training step instrumented, SB3's and SBX's TD3
with rl-baselines3-zoo's settings, and a population in the real training loop."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from tatd3.agent import TATD3Agent
from tatd3.buffer import PopulationBatch, ReplayBuffer
from tatd3.config import AgentConfig, EnvConfig, TrackingConfig
from tatd3.envs import make_env

ENV_ID = "BipedalWalker-v3"
HIDDEN = [400, 300]
BATCH = 256
# rl-baselines3-zoo's TD3 hyperparameters for BipedalWalker-v3.
ZOO_TD3 = {
    "gamma": 0.98,
    "buffer_size": 200_000,
    "learning_rate": 1e-3,
    "batch_size": BATCH,
    "train_freq": 1,
    "gradient_steps": 1,
    "policy_kwargs": {"net_arch": HIDDEN},
}


class OurContender:
    """Our training loop's step, instrumented: env, action, sample, update, logging."""

    def __init__(
        self, name: str, cfg: AgentConfig, learning_starts: int, workdir: Path, seed: int = 0
    ):
        self.name, self.cfg = name, cfg
        self.env = make_env(EnvConfig(id=ENV_ID))
        obs_dim, act_dim = self.env.observation_space.shape[0], self.env.action_space.shape[0]
        self.agent = TATD3Agent(obs_dim, act_dim, cfg, torch.device("cpu"), seed)
        self.buffer = ReplayBuffer(200_000, obs_dim, act_dim, seed)
        # Sampled as the trainer samples a run's batch: one member's (1, B, ...).
        self.batches = PopulationBatch([self.buffer], [BATCH], torch.device("cpu"))
        self.rng = np.random.default_rng(seed)
        self.obs, _ = self.env.reset(seed=seed)
        self.logger = _bench_logger(workdir, name)
        self.times = {k: 0.0 for k in ("env", "action", "sample", "critic", "actor", "logging")}
        self.n_critic_only = self.n_with_actor = 0
        self.t_critic_only = self.t_with_actor = 0.0
        self.steps = 0
        for _ in range(learning_starts):
            self._step(self.rng.uniform(-1, 1, act_dim).astype(np.float32))

    def _step(self, action: np.ndarray) -> None:
        t0 = time.perf_counter()
        next_obs, reward, term, trunc, info = self.env.step(action)
        self.buffer.add(self.obs, action, reward, next_obs, term)
        self.obs = self.env.reset()[0] if term or trunc else next_obs
        self.times["env"] += time.perf_counter() - t0

    def run(self, n: int) -> float:
        """``n`` learning steps; returns env steps/s."""
        perf = time.perf_counter
        start = perf()
        for _ in range(n):
            t0 = perf()
            action = self.agent.explore(self.obs, 0.1, self.rng)
            t1 = perf()
            self.times["action"] += t1 - t0
            self._step(action)
            t2 = perf()
            batch = self.batches.sample([True])
            t3 = perf()
            self.times["sample"] += t3 - t2
            did_actor = self.agent.update(batch)
            t4 = perf()
            if did_actor:
                self.n_with_actor += 1
                self.t_with_actor += t4 - t3
            else:
                self.n_critic_only += 1
                self.t_critic_only += t4 - t3
            self.steps += 1
            if self.steps % 1000 == 0:
                self.logger.log_metrics(
                    {
                        "train/critic_loss": self.agent.last_critic_loss.item(),
                        "train/actor_loss": self.agent.last_actor_loss.item(),
                        "train/q_mean": self.agent.last_q_mean.item(),
                    },
                    self.steps,
                )
            if self.steps % 200 == 0:  # about an episode's worth of per-episode metrics
                self.logger.log_metrics({"train/episode_return": 0.0}, self.steps)
            self.times["logging"] += perf() - t4
        return n / (perf() - start)

    def breakdown(self) -> dict[str, float]:
        """Milliseconds per env step in each phase."""
        critic = self.t_critic_only / max(self.n_critic_only, 1)
        with_actor = self.t_with_actor / max(self.n_with_actor, 1)
        n = max(self.steps, 1)
        actor_share = max(with_actor - critic, 0.0) * self.n_with_actor / n
        out = {k: 1e3 * v / n for k, v in self.times.items() if k not in ("critic", "actor")}
        out["env"] = 1e3 * self.times["env"] / (n + 1)
        out["critic_update"] = 1e3 * critic
        out["actor_update"] = 1e3 * actor_share
        return out

    def update_only(self, n: int) -> float:
        """Updates/s on a filled buffer, nothing else."""
        for _ in range(10):
            self.agent.update(self.batches.sample([True]))
        start = time.perf_counter()
        for _ in range(n):
            self.agent.update(self.batches.sample([True]))
        return n / (time.perf_counter() - start)


def _bench_logger(workdir: Path, name: str):
    """A real MLflow logger (run ``name``) into a throwaway sqlite store in ``workdir``, so
    logging costs what it costs; the contenders share the store (a new one's schema
    migrations cost ~5 s of a core, which no contender's steps include)."""
    from tatd3.config import Config
    from tatd3.tracking import make_logger

    (workdir / name).mkdir(parents=True, exist_ok=True)
    uri = f"sqlite:///{workdir / 'mlflow.db'}"
    cfg = Config(tracking=TrackingConfig(uri=uri, experiment="bench", run_name=name))
    return make_logger(cfg, workdir / name / "run")


class PeerContender:
    """SB3 or SBX TD3 with the zoo settings; measures its learning phase with a callback."""

    def __init__(self, name: str, module: str, learning_starts: int, seed: int = 0):
        import gymnasium as gym

        lib = __import__(module)
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.noise import NormalActionNoise

        self.name = name
        env = gym.make(ENV_ID)
        act_shape = env.action_space.shape
        noise = NormalActionNoise(np.zeros(act_shape), 0.1 * np.ones(act_shape))
        self.model = lib.TD3(
            "MlpPolicy",
            env,
            action_noise=noise,
            learning_starts=learning_starts,
            seed=seed,
            verbose=0,
            **ZOO_TD3,
        )
        self.model.learn(total_timesteps=learning_starts + 50)  # fill + compile/warm up

        class Clock(BaseCallback):
            def _on_step(self) -> bool:
                return True

        self.callback = Clock()

    def run(self, n: int) -> float:
        start = time.perf_counter()
        self.model.learn(total_timesteps=n, reset_num_timesteps=False, callback=self.callback)
        return n / (time.perf_counter() - start)


def peer_or_none(name: str, module: str, learning_starts: int):
    try:
        return PeerContender(name, module, learning_starts)
    except ImportError as exc:
        print(f"bench: {name} skipped ({exc.name or exc} not installed; pip install -e '.[bench]')")
        return None


class PopulationContender:
    """``size`` TATD3 members in the real training loop (tatd3.trainer.Trainer), tracking off."""

    def __init__(
        self, size: int, precision: str, learning_starts: int, threads: int, workdir: Path
    ) -> None:
        from tatd3.config import Config, TrainConfig
        from tatd3.logger import NullLogger
        from tatd3.member import Member
        from tatd3.trainer import Trainer

        self.size = size
        tmp = workdir / f"pop{size}-{precision}"
        members = []
        for p in range(size):
            config = Config(
                env=EnvConfig(id=ENV_ID),
                agent=AgentConfig(
                    hidden_sizes=HIDDEN, batch_size=BATCH, precision=precision, buffer_size=200_000
                ),
                train=TrainConfig(
                    total_steps=10**8, learning_starts=learning_starts, eval_every=10**8,
                    checkpoint_every=10**8, threads=threads, progress=False, seed=p,
                ),
                tracking=TrackingConfig(enabled=False),
            )  # fmt: skip
            members.append(Member(p, config, tmp / f"m{p}", None, NullLogger()))
        self.trainer = Trainer(members, tmp)
        self.trainer.start()
        for _ in range(learning_starts + 10):  # fill the buffers, warm up the update
            self.trainer.iteration()

    def run(self, n: int) -> float:
        """``n`` lockstep learning steps; returns member env steps/s."""
        start = time.perf_counter()
        for _ in range(n):
            self.trainer.iteration()
        return self.size * n / (time.perf_counter() - start)
