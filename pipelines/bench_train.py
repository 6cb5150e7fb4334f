"""Training throughput of the forward models: forward + backward of the MSE loss on random inputs.

Prints one JSON row per model: ``{"cell": "dcm"|"lstm"|"rnn"|"torch-lstm", "samples_per_s": ...}``
plus the settings. ``dcm-autograd`` / ``lstm-autograd`` run our cells through plain autograd instead
of the hand-written BPTT. ``torch-lstm`` is ``torch.nn.LSTM(step_width, blocks*cells, num_layers=2)`` and a
linear output layer: the same width, torch's own (C++) recurrent kernel, no peepholes.

    python pipelines/bench_train.py --joints 20 --batch 128 --threads 1 --seconds 5 [--clock thread] [--rounds 3]

With ``--rounds R`` the models take turns (dcm, torch-lstm, dcm, torch-lstm, …), each round ``seconds / R``
per model, and each model's best round is kept: on a shared virtual machine the host's load comes and
goes over seconds, and taking turns gives every model the same chances of a quiet moment.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from torch import nn

from dcmik_cli.application.allocator import keep_freed_memory
from dcmik_cli.kernels import fastcell
from dcmik_cli.learning.model import ModelConfig, PoseModel


class TorchLSTM(nn.Module):
    def __init__(self, step_width: int, hidden: int) -> None:
        super().__init__()
        self.lstm = nn.LSTM(step_width, hidden, num_layers=2, batch_first=True)
        self.out = nn.Linear(hidden, 9)

    def core(self, u: torch.Tensor) -> torch.Tensor:
        y, _ = self.lstm(u)
        return self.out(y[:, -1])


def bench(
    model: nn.Module, u: torch.Tensor, target: torch.Tensor, seconds: float, min_iters: int, clock=time.perf_counter
) -> float:
    def one() -> None:
        model.zero_grad(set_to_none=True)
        loss = torch.nn.functional.mse_loss(model.core(u), target)
        loss.backward()

    for _ in range(3):  # warm-up
        one()
    iters, start = 0, clock()
    while iters < min_iters or clock() - start < seconds:
        one()
        iters += 1
    return iters * u.shape[0] / (clock() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--joints", type=int, default=20)
    ap.add_argument("--step-width", type=int, default=3)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--blocks", type=int, default=24)
    ap.add_argument("--cells", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=5.0, help="time per model")
    ap.add_argument("--min-iters", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--clock",
        choices=("wall", "thread"),
        default="wall",
        help="thread: CPU time of this thread (with --threads 1 on a CPU: steady on a shared, loaded machine)",
    )
    ap.add_argument(
        "--models", default="dcm,lstm,torch-lstm", help="comma list: dcm lstm rnn torch-lstm dcm-autograd ..."
    )
    ap.add_argument("--rounds", type=int, default=1, help="the models take turns this many times; best round kept")
    args = ap.parse_args()

    keep_freed_memory()  # as `dcmik` does: step buffers reused, not faulted in afresh each step
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    u = torch.randn(args.batch, args.joints, args.step_width, device=device)
    target = torch.randn(args.batch, 9, device=device)
    models: dict[str, nn.Module] = {}
    for name in args.models.split(","):
        if name == "torch-lstm":
            model: nn.Module = TorchLSTM(args.step_width, args.blocks * args.cells)
        else:
            cell = name.removesuffix("-autograd")
            cfg = ModelConfig(cell=cell, blocks=args.blocks, cells=args.cells, step_width=args.step_width)
            model = PoseModel(cfg)
            model.fused = not name.endswith("-autograd")  # "dcm-autograd": without the fused BPTT
        models[name] = model.to(device).train()
    clock = time.thread_time if args.clock == "thread" else time.perf_counter
    rounds = max(1, args.rounds)
    rates: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(rounds):
        for name, model in models.items():
            rates[name].append(bench(model, u, target, args.seconds / rounds, args.min_iters, clock))
    for name, model in models.items():
        row = {
            "cell": name,
            "samples_per_s": round(max(rates[name]), 1),
            "rounds": [round(r, 1) for r in rates[name]],
            "joints": args.joints,
            "batch": args.batch,
            "hidden": args.blocks * args.cells,
            "threads": args.threads,
            "device": str(device),
            "clock": args.clock,
            "params": sum(p.numel() for p in model.parameters()),
            "fastcell": fastcell.ops()
            is not None,  # the gated cells' compiled steps ran (dcmik_cli/kernels/fastcell.py)
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
