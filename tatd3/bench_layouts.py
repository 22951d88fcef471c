"""``tatd3 bench population=...``'s layout rows: each population size split into one process
a core, one torch thread each (what ``tatd3 train``, ``tatd3 compare`` and a sweep run by
default), beside the rows of one process on every thread (:func:`tatd3.bench.population_rows`).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import tempfile
from pathlib import Path


def _part(size: int, precision: str, steps: int, learning_starts: int) -> float:
    """One part's member env steps/s, in a process of its own on one thread."""
    from tatd3.bench_contenders import PopulationContender
    from tatd3.process import limit_threads

    limit_threads(1)
    with tempfile.TemporaryDirectory(prefix="tatd3-bench-") as workdir:
        return PopulationContender(size, precision, learning_starts, 1, Path(workdir)).run(steps)


def split_rows(
    sizes: list[int], steps: int, learning_starts: int, flops: float, precisions: list[str]
) -> list[dict]:
    """For each size of at least the core count: the members in one population a core, all
    running at once; their summed member steps/s, and the roofline fraction of that over
    the cores' one-thread GEMM rate (each row's ceiling: ``ceiling_flops_per_s`` on one
    thread, times the cores)."""
    import torch

    from tatd3.bench import ceiling_flops_per_s, gemm_flops_per_s

    cores = len(os.sched_getaffinity(0))
    if cores < 2:
        return []
    torch.set_num_threads(1)
    fp32 = gemm_flops_per_s(n=1024, repeats=5)
    rows = []
    for precision in precisions:
        torch.set_num_threads(1)
        gemm = ceiling_flops_per_s(precision, n=1024, repeats=5, fp32=fp32) * cores
        for size in (s for s in sizes if s >= cores):
            parts = [size // cores + (i < size % cores) for i in range(cores)]
            with mp.get_context("spawn").Pool(cores) as pool:
                rate = sum(pool.starmap(_part, [(n, precision, steps, learning_starts)
                                                for n in parts]))  # fmt: skip
            layout = " + ".join(map(str, parts))
            rows.append({
                "size": size, "precision": precision, "layout": f"{cores} processes ({layout})",
                "threads_each": 1, "member_steps_per_s": rate, "steps": steps,
                "ceiling_flops_per_s": gemm, "roofline_fraction": rate * flops / gemm,
            })  # fmt: skip
            print(f"bench population {size} {precision} as {cores} processes ({layout}), 1 "
                  f"thread each: {rate:.1f} member steps/s, {rate * flops / gemm:.2f} of the "
                  "roofline", flush=True)  # fmt: skip
    return rows
