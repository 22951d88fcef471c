"""``tatd3 bench``: training throughput against Stable-Baselines3 and SBX TD3, in one process.

Every contender learns BipedalWalker-v3 with UTD 1, batch 256 and hidden [400, 300] on the
same number of threads; contenders alternate over several rounds and the median env
steps/s of the learning phase (after ``learning_starts``) is reported. Peers that are not
installed (the ``bench`` extra) are skipped with a note.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from tatd3.agent import TATD3Agent
from tatd3.bench_contenders import (
    BATCH,
    ENV_ID,
    HIDDEN,
    OurContender,
    PeerContender,
    PopulationContender,
    peer_or_none,
)
from tatd3.bench_layouts import split_rows
from tatd3.config import AgentConfig, EnvConfig
from tatd3.envs import make_env
from tatd3.errors import UserError
from tatd3.evaluation import evaluate_policy
from tatd3.process import native_bf16


def update_flops(obs_dim: int, act_dim: int, cfg: AgentConfig) -> float:
    """Multiply-adds x 2 of one update (critic step + 1/policy_delay of an actor step)."""

    def mlp(sizes: list[int]) -> int:
        return sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))

    actor = mlp([obs_dim, *cfg.hidden_sizes, act_dim])
    critic = mlp([obs_dim + act_dim, *cfg.hidden_sizes, 1])
    first_critic = (obs_dim + act_dim) * cfg.hidden_sizes[0]
    k, b = cfg.n_actors, cfg.batch_size
    # Targets: K target actors and 2 target critics forward.
    target = b * (k * actor + 2 * critic)
    # Critic step: forward + backward (weight grads everywhere, input grads past layer 1).
    critic_step = b * 2 * (critic + critic + (critic - first_critic))
    # Actor step: K actors fwd+bwd, critics (frozen: input grads only) on K*B samples.
    n_q = 1 if cfg.actor_q == "q1" else 2
    actor_step = b * k * (3 * actor + n_q * (critic + critic))
    return 2.0 * (target + critic_step + actor_step / cfg.policy_delay)


def gemm_flops_per_s(n: int = 2048, repeats: int = 10, dtype=torch.float32) -> float:
    """Measured matmul throughput on this process's threads (fp32, or ``dtype``): the fastest
    of ``repeats`` products, as a ceiling should be (a neighbour's burst on a shared host
    slows some products; none runs faster than the hardware)."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b  # warm-up: packing buffers, thread pool
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2.0 * n**3 / best


def ceiling_flops_per_s(
    precision: str, n: int = 2048, repeats: int = 10, fp32: float | None = None
) -> float:
    """The GEMM rate an update in ``precision`` can reach here: fp32's, and for bf16 the
    larger of bf16's and fp32's. An autocast update runs some products in fp32 (and where
    bf16 is emulated, its products are fp32 inside), so bf16's own rate alone is no ceiling:
    on a Zen 3 a 1024-square bf16 product runs at ~1 GFLOP/s while the bf16 loop's update
    reached ~4. ``fp32``: that rate, already measured at this size and these threads.

    Where bf16 is emulated, its rate is measured on 512-square products (a 2048-square one
    takes ~17 s there): only to confirm that it stays below fp32's."""
    from tatd3.process import native_bf16

    fp32 = fp32 if fp32 is not None else gemm_flops_per_s(n, repeats)
    if precision != "bf16":
        return fp32
    size = 512 if native_bf16() is False else n
    return max(fp32, gemm_flops_per_s(size, min(repeats, 5), dtype=torch.bfloat16))


def machine() -> str:
    """The machine as runs name it (CPU model, family and model, cores, torch version), then
    the threads, torch's CPU capability and whether bf16 is native."""
    from tatd3.process import machine_name, native_bf16

    threads = torch.get_num_threads()
    capability = torch.backends.cpu.get_cpu_capability()  # e.g. AVX512, or AMX where present
    bf16 = {True: "yes", False: "no (emulated: slow)", None: "unknown"}[native_bf16()]
    return (
        f"{machine_name()}, {threads} threads, cpu capability {capability}, "
        f"bf16 instructions {bf16}"
    )


def _solo_process(kind: str, steps: int, learning_starts: int) -> float:
    # One of two processes side by side, 1 thread each: what `sweep workers=2` runs today.
    from tatd3.process import limit_threads

    limit_threads(1)
    if kind == "tatd3":
        with tempfile.TemporaryDirectory(prefix="tatd3-bench-") as workdir:
            return PopulationContender(1, "fp32", learning_starts, 1, Path(workdir)).run(steps)
    peer = PeerContender("sb3_td3", "stable_baselines3", learning_starts)
    return peer.run(steps)


def two_processes(kind: str, steps: int, learning_starts: int) -> float | None:
    """Summed env steps/s of two processes with 1 thread each, run at the same time."""
    import multiprocessing as mp

    if kind == "sb3":
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            return None
    with mp.get_context("spawn").Pool(2) as pool:
        rates = pool.starmap(_solo_process, [(kind, steps, learning_starts)] * 2)
    return float(sum(rates))


def population_rows(
    sizes: list[int], steps: int, learning_starts: int, threads: int, workdir: Path
) -> list:
    """Member env steps/s of the training loop for each population size, fp32 and bf16, and
    each row's ``roofline_fraction``: its member updates/s (one per member step) times an
    update's FLOPs over a 1024-square GEMM's rate in the row's precision and threads.

    Where this CPU emulates bf16 (no ``avx512_bf16``/``amx_bf16``: ~12x slower than fp32),
    its rows are marked ``emulated`` and measure a tenth of ``steps`` (at least 10), about
    the same time as fp32's. Each row's ceiling is :func:`ceiling_flops_per_s`."""
    from tatd3.process import native_bf16

    rows = []
    env = make_env(EnvConfig(id=ENV_ID))
    dims = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    flops = update_flops(*dims, AgentConfig(hidden_sizes=HIDDEN, batch_size=BATCH))
    torch.set_num_threads(threads)
    fp32 = gemm_flops_per_s(n=1024, repeats=5)
    for precision in ("fp32", "bf16"):
        torch.set_num_threads(threads)
        gemm = ceiling_flops_per_s(precision, n=1024, repeats=5, fp32=fp32)
        emulated = precision == "bf16" and native_bf16() is False
        n = max(10, steps // 10) if emulated else steps
        for size in sizes:
            contender = PopulationContender(size, precision, learning_starts, threads, workdir)
            rate = contender.run(n)
            rows.append({
                "size": size, "precision": precision, "member_steps_per_s": rate, "steps": n,
                "emulated": emulated, "ceiling_flops_per_s": gemm,
                "roofline_fraction": rate * flops / gemm,
            })  # fmt: skip
            note = " (bf16 emulated on this CPU)" if emulated else ""
            print(f"bench population {size} {precision}: {rate:.1f} member steps/s, "
                  f"{rate * flops / gemm:.2f} of the roofline{note}", flush=True)  # fmt: skip
            torch.set_num_threads(threads)
    return rows


def eval_overhead(agent: TATD3Agent, episodes: int = 20) -> dict:
    """Vectorised deterministic evaluation versus as many raw env steps with random actions."""
    env_cfg = EnvConfig(id=ENV_ID)
    start = time.perf_counter()
    result = evaluate_policy(agent.member_policy(0), env_cfg, episodes, seed=123)
    eval_s = time.perf_counter() - start
    env = make_env(env_cfg, shaping=False)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    env.reset(seed=0)
    act_dim = env.action_space.shape[0]
    for _ in range(result["steps"]):
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, act_dim).astype(np.float32))
        if term or trunc:
            env.reset()
    raw_s = time.perf_counter() - start
    env.close()
    return {
        "episodes": episodes,
        "env_steps": result["steps"],
        "eval_s": eval_s,
        "raw_random_s": raw_s,
        "ratio": eval_s / raw_s,
    }


def run_bench(
    steps: int,
    rounds: int,
    learning_starts: int,
    threads: int,
    precision: str = "fp32",
    eval_episodes: int = 20,
    population: list[int] | None = None,
) -> dict:
    """Measure everything; returns the JSON dict of docs/design.md's keys plus the breakdowns.

    ``precision`` applies to our two contenders only (the peers are always fp32).
    """
    # The contenders' scratch (MLflow stores, population dirs) goes when the bench ends.
    with tempfile.TemporaryDirectory(prefix="tatd3-bench-") as workdir:
        return _run_bench(
            steps, rounds, learning_starts, threads, precision, eval_episodes, population,
            Path(workdir),
        )  # fmt: skip


def _rounds(contenders: list, rounds: int, steps: int) -> dict[str, list[float]]:
    """Each contender's env steps/s per round, the contenders alternating within a round."""
    rates: dict[str, list[float]] = {c.name: [] for c in contenders}
    for r in range(rounds):
        for c in contenders:
            rates[c.name].append(c.run(steps))
        print(
            f"bench round {r + 1}/{rounds}: "
            + ", ".join(f"{k} {v[-1]:.1f}" for k, v in rates.items())
            + " env steps/s",
            flush=True,
        )
    return rates


def _run_bench(
    steps: int,
    rounds: int,
    learning_starts: int,
    threads: int,
    precision: str,
    eval_episodes: int,
    population: list[int] | None,
    workdir: Path,
) -> dict:
    torch.set_num_threads(threads)
    ours = {"hidden_sizes": HIDDEN, "batch_size": BATCH, "precision": precision}
    tatd3 = OurContender("tatd3", AgentConfig(**ours), learning_starts, workdir)
    td3_cfg = AgentConfig(n_actors=1, actor_q="q1", **ours)
    td3 = OurContender("td3_mode", td3_cfg, learning_starts, workdir)
    contenders = [tatd3, td3]
    for peer in (
        peer_or_none("sb3_td3", "stable_baselines3", learning_starts),
        peer_or_none("sbx_td3", "sbx", learning_starts),
    ):
        if peer is not None:
            contenders.append(peer)
    rates = _rounds(contenders, rounds, steps)
    result = {
        **_rates_and_roofline(tatd3, td3, rates, steps, precision),
        "precision": precision,
        "eval_vs_raw_env": eval_overhead(tatd3.agent, eval_episodes),
        "ms_per_step": {"tatd3": tatd3.breakdown(), "td3_mode": td3.breakdown()},
        "rounds": rates,
        "steps_per_round": steps,
        "threads": threads,
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d"),
    }
    for contender in (tatd3, td3):  # closed before their store is deleted
        contender.logger.finish("FINISHED")
    if population:
        result["population"] = population_rows(population, steps, learning_starts, threads, workdir)
        result["population_split"] = split_rows(
            population, steps, learning_starts, result["update_flops"],
            ["fp32", "bf16"] if native_bf16() else ["fp32"],
        )  # fmt: skip
        # Two one-thread processes of one member each: the split row of a population the
        # size of the cores, where there is one (2 cores), else measured here.
        split = result["population_split"]
        same = [r["member_steps_per_s"] for r in split if r["size"] == 2 and
                r["precision"] == "fp32" and r["layout"].startswith("2 ")]  # fmt: skip
        today = same[0] if same else two_processes("tatd3", steps, learning_starts)
        result["sweep_today_steps_per_s"] = today
        result["sb3_two_processes_steps_per_s"] = two_processes("sb3", steps, learning_starts)
        result["machine"] = machine()
    return result


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def _ceiling(contender: OurContender, update_flops: float, gemm: float) -> float:
    """Env steps/s if every update ran at the measured gemm rate and the rest of a step (env,
    action, sample, logging) cost what it cost here: the best this CPU allows."""
    parts = contender.breakdown()
    rest = sum(v for k, v in parts.items() if k not in ("critic_update", "actor_update"))
    return 1.0 / (update_flops / gemm + rest / 1e3)


def _rates_and_roofline(
    tatd3: OurContender,
    td3: OurContender,
    rates: dict[str, list[float]],
    steps: int,
    precision: str = "fp32",
) -> dict:
    """Median env steps/s of each contender, their ratios, and each of ours against the
    roofline: the update's FLOPs at the GEMM rate ``precision`` can reach here."""
    med = {k: statistics.median(v) for k, v in rates.items()}
    obs_dim, act_dim = tatd3.agent.obs_dim, tatd3.agent.act_dim
    flops = update_flops(obs_dim, act_dim, tatd3.cfg)
    flops_td3 = update_flops(obs_dim, act_dim, td3.cfg)
    gemm = ceiling_flops_per_s(precision)
    n_updates = min(200, steps)
    upd = tatd3.update_only(n_updates)
    upd_td3 = td3.update_only(n_updates)
    sb3, sbx = med.get("sb3_td3"), med.get("sbx_td3")
    ratio = _ratio
    roof, roof_td3 = _ceiling(tatd3, flops, gemm), _ceiling(td3, flops_td3, gemm)
    return {
        "tatd3_steps_per_s": med["tatd3"],
        "td3_mode_steps_per_s": med["td3_mode"],
        "sb3_td3_steps_per_s": sb3,
        "sbx_td3_steps_per_s": sbx,
        "ratio": ratio(med["tatd3"], sb3),
        "ratio_td3_mode": ratio(med["td3_mode"], sb3),
        "ratio_sbx": ratio(med["tatd3"], sbx),
        "ratio_td3_mode_sbx": ratio(med["td3_mode"], sbx),
        "update_flops": flops,
        "update_flops_td3_mode": flops_td3,
        "gemm_flops_per_s": gemm,
        "roofline_fraction": flops * med["tatd3"] / gemm,
        "roofline_fraction_td3_mode": flops_td3 * med["td3_mode"] / gemm,
        "update_only_updates_per_s": upd,
        "update_only_updates_per_s_td3_mode": upd_td3,
        "update_only_roofline_fraction": flops * upd / gemm,
        "roofline_steps_per_s": roof,
        "roofline_steps_per_s_td3_mode": roof_td3,
        "ratio_at_roofline": ratio(roof, sb3),
        "ratio_td3_mode_at_roofline": ratio(roof_td3, sb3),
        "ratio_td3_mode_sbx_at_roofline": ratio(roof_td3, sbx),
    }


# What print_human shows of the result, in its order.
HUMAN_KEYS = (
    "tatd3_steps_per_s",
    "td3_mode_steps_per_s",
    "sb3_td3_steps_per_s",
    "sbx_td3_steps_per_s",
    "ratio",
    "ratio_td3_mode",
    "ratio_sbx",
    "ratio_td3_mode_sbx",
    "update_only_updates_per_s",
    "update_only_updates_per_s_td3_mode",
    "roofline_fraction",
    "roofline_fraction_td3_mode",
    "update_only_roofline_fraction",
    "roofline_steps_per_s",
    "roofline_steps_per_s_td3_mode",
    "ratio_at_roofline",
    "ratio_td3_mode_at_roofline",
)


def print_human(result: dict) -> None:
    """The figures as a short table."""

    def fmt(v):
        return "-" if v is None else f"{v:.2f}" if isinstance(v, float) else str(v)

    print(f"\nmachine: {result['machine']}  ({result['date']})")
    for key in HUMAN_KEYS:
        print(f"  {key:38s} {fmt(result[key])}")
    print(f"  {'update_flops (GFLOP)':38s} {result['update_flops'] / 1e9:.3f}")
    print(f"  {'gemm_flops_per_s (GFLOP/s)':38s} {result['gemm_flops_per_s'] / 1e9:.1f}")
    ev = result["eval_vs_raw_env"]
    print(
        f"  evaluation: {ev['episodes']} episodes ({ev['env_steps']} env steps) in "
        f"{ev['eval_s']:.2f}s vs {ev['raw_random_s']:.2f}s raw random: {ev['ratio']:.2f}x"
    )
    for row in result.get("population", []):
        print(
            f"  population {row['size']:>3} {row['precision']}: "
            f"{row['member_steps_per_s']:.1f} member env steps/s, "
            f"{row['roofline_fraction']:.2f} of the roofline"
            + (" (bf16 emulated on this CPU)" if row["emulated"] else "")
        )
    for row in result.get("population_split", []):
        print(f"  population {row['size']:>3} {row['precision']} as {row['layout']}, 1 thread "
              f"each: {row['member_steps_per_s']:.1f}, {row['roofline_fraction']:.2f} of the "
              "roofline")  # fmt: skip
    if "sweep_today_steps_per_s" in result:
        print(f"  sweep today (2 processes x 1 thread): {fmt(result['sweep_today_steps_per_s'])}")
        print(f"  SB3 TD3, 2 processes x 1 thread: {fmt(result['sb3_two_processes_steps_per_s'])}")
    for name, parts in result["ms_per_step"].items():
        total = sum(parts.values())
        print(
            f"  ms per step, {name}: "
            + ", ".join(f"{k} {v:.2f}" for k, v in parts.items())
            + f"  (sum {total:.2f})"
        )


def _sizes(raw: str) -> list[int] | None:
    if not raw:
        return None
    try:
        sizes = [int(x) for x in raw.split(",")]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 1:
        raise UserError(f"population={raw!r} is invalid; allowed: sizes >= 1, e.g. 1,4,8,16")
    return sizes


def _bench_options(rest: list[str]) -> dict:
    """``tatd3 bench``'s key=value options, each checked (a bad one is one line)."""
    from tatd3.command import parse_kv
    from tatd3.process import default_threads

    defaults = {"steps": 2000, "rounds": 3, "threads": default_threads(), "learning_starts": 1000,
                "precision": "fp32", "eval_episodes": 20, "population": "", "out": ""}  # fmt: skip
    opts = parse_kv(rest, defaults, "bench")
    if opts["steps"] < 100 or opts["rounds"] < 1 or opts["threads"] < 1:
        raise UserError("bench needs steps >= 100, rounds >= 1 and threads >= 1")
    if opts["eval_episodes"] < 1 or opts["learning_starts"] < BATCH:
        raise UserError(f"bench needs eval_episodes >= 1 and learning_starts >= {BATCH}")
    if opts["precision"] not in ("fp32", "bf16"):
        raise UserError(f"precision={opts['precision']!r} is not one of: fp32, bf16")
    return opts


def cmd_bench(args: list[str], command_line: str = "tatd3 bench") -> int:
    """``tatd3 bench [--json] [steps=2000 rounds=3 threads=N learning_starts=1000 precision=fp32
    eval_episodes=20 population=1,4,8,16]``."""
    from tatd3.process import limit_threads

    as_json = "--json" in args
    rest = [a for a in args if a != "--json"]
    if any(a in ("-h", "--help") for a in rest):
        print(cmd_bench.__doc__)
        return 0
    opts = _bench_options(rest)
    sizes = _sizes(opts["population"])
    limit_threads(opts["threads"])
    stdout = sys.stdout
    if as_json:
        sys.stdout = sys.stderr  # progress to stderr, JSON alone on stdout
    try:
        result = run_bench(
            opts["steps"],
            opts["rounds"],
            opts["learning_starts"],
            opts["threads"],
            opts["precision"],
            opts["eval_episodes"],
            sizes,
        )
    finally:
        sys.stdout = stdout
    if opts["out"]:
        Path(opts["out"]).write_text(json.dumps(result, indent=2) + "\n")
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        print_human(result)
    return 0
