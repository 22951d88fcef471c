"""Which form of a solo agent's ensemble forward is fastest: the ensemble's batched products
(``EnsembleMLP``: one wide product for the shared first layer, ``baddbmm`` after it) against
one ``addmm`` chain per member (SB3's form: K actors or 2 critics as separate networks).

    python experiments/layer_forms.py --threads 1,2 --rounds 10 \\
        --out experiments/results/layer_forms_zen5.json

Times one forward and backward (to every weight) at BipedalWalker's sizes, batch 256,
[400, 300], fp32: the twin critics (2 x 28 -> 1), one actor (24 -> 4, tanh) and two actors.
The two forms alternate within each round; the JSON holds each form's median milliseconds,
their ratio (ensemble over per-member: above 1, the per-member chain is faster), how many
rounds the per-member chain won, and their largest difference in output (the forms order
the float operations differently). Run it with nothing else on the machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from tatd3.bench import machine
from tatd3.networks import EnsembleMLP

BATCH, HIDDEN = 256, [400, 300]
NETS = {  # name: (members, in, out, output activation)
    "critics": (2, 28, 1, None),
    "actor": (1, 24, 4, "tanh"),
    "two_actors": (2, 24, 4, "tanh"),
}


def per_member(net: EnsembleMLP, x: torch.Tensor) -> torch.Tensor:
    """The ensemble's outputs ``(m, B, out)`` from one addmm chain per member."""
    weights = [layer.weight.unbind(0) for layer in net.layers]
    biases = [layer.bias.unbind(0) for layer in net.layers]
    last = len(net.layers) - 1
    outs = []
    for i in range(net.n):
        h = x
        for j in range(len(net.layers)):
            h = torch.addmm(biases[j][i], h, weights[j][i])
            h = torch.relu(h) if j < last else h
        outs.append(h)
    out = torch.stack(outs)
    return torch.tanh(out) if net.output_activation == "tanh" else out


def time_ms(step, n: int) -> float:
    for _ in range(10):
        step()
    start = time.perf_counter()
    for _ in range(n):
        step()
    return 1e3 * (time.perf_counter() - start) / n


def measure(name: str, rounds: int, n: int) -> dict:
    members, fan_in, fan_out, act = NETS[name]
    torch.manual_seed(0)
    net = EnsembleMLP(members, fan_in, HIDDEN, fan_out, act)
    x = torch.randn(BATCH, fan_in)
    forms = {"ensemble": net, "per_member": lambda x: per_member(net, x)}

    def fwd_bwd(form):
        def step():
            net.zero_grad(set_to_none=True)
            form(x).sum().backward()

        return step

    times: dict[str, list[float]] = {k: [] for k in forms}
    for _ in range(rounds):
        for key, form in forms.items():
            times[key].append(time_ms(fwd_bwd(form), n))
    with torch.no_grad():
        diff = (net(x) - per_member(net, x)).abs().max().item()
    ens, per = statistics.median(times["ensemble"]), statistics.median(times["per_member"])
    wins = sum(p < e for e, p in zip(times["ensemble"], times["per_member"], strict=True))
    return {
        "ensemble_ms": ens, "per_member_ms": per, "ensemble_over_per_member": ens / per,
        "per_member_wins": f"{wins}/{rounds}", "max_output_difference": diff, "rounds": times,
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--calls", type=int, default=100, help="fwd+bwd calls a round")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    result: dict = {"batch": BATCH, "hidden": HIDDEN, "precision": "fp32", "by_threads": {}}
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        rows = {name: measure(name, args.rounds, args.calls) for name in NETS}
        result["by_threads"][threads] = rows
        for name, row in rows.items():
            print(
                f"{threads} thread(s) {name:10s} ensemble {row['ensemble_ms']:.2f} ms, "
                f"per member {row['per_member_ms']:.2f} ms, "
                f"ratio {row['ensemble_over_per_member']:.3f}, wins {row['per_member_wins']}",
                flush=True,
            )
    result["machine"] = machine()
    result["date"] = time.strftime("%Y-%m-%d")
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
