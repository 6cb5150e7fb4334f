"""Profiles of the forward model's hot paths: one training step and one Jacobian, top operators.

Prints ``torch.profiler`` tables (self CPU time, operator counts) of a DCM (or LSTM / RNN / torch-lstm)
training step (forward + backward of the MSE loss, as in ``pipelines/bench_train.py``), and with
``--jacobian`` the per-call time of :meth:`PoseModel.jacobian` (both paths) against the nine-pass
autograd :func:`dcmik_cli.solving.solvers.jacobian` on Panda-sized (dof 7, step width 1) and 40-joint-chain
(dof 120) inputs.

    python pipelines/profile_model.py --joints 20 --batch 128 --threads 1 --rows 25
    python pipelines/profile_model.py --jacobian --threads 1
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.profiler import ProfilerActivity, profile

from dcmik_cli.learning.model import ModelConfig, PoseModel


def train_step_profile(args: argparse.Namespace) -> None:
    torch.manual_seed(0)
    u = torch.randn(args.batch, args.joints, 3)
    target = torch.randn(args.batch, 9)
    if args.cell == "torch-lstm":
        from bench_train import TorchLSTM  # type: ignore[import-not-found]

        model: torch.nn.Module = TorchLSTM(3, args.blocks * args.cells)
    else:
        model = PoseModel(ModelConfig(cell=args.cell, blocks=args.blocks, cells=args.cells))

    def one() -> None:
        model.zero_grad(set_to_none=True)
        torch.nn.functional.mse_loss(model.core(u), target).backward()

    for _ in range(3):
        one()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(args.steps):
            one()
    events = prof.key_averages()
    calls = sum(e.count for e in events if e.key.startswith("aten::")) / args.steps
    print(f"{args.cell}: {args.joints} joints, batch {args.batch}, {args.steps} steps profiled")
    print(f"aten operator calls per training step (all levels): {calls:.0f}")
    print(events.table(sort_by="self_cpu_time_total", row_limit=args.rows))


def _time(fn, reps: int) -> float:
    fn()
    t0 = time.thread_time()
    for _ in range(reps):
        fn()
    return (time.thread_time() - t0) / reps


def jacobian_timing(args: argparse.Namespace) -> None:
    from dcmik_cli.solving.solvers import jacobian as nine_pass

    for name, steps, width in (("panda (dof 7)", 7, 1), ("chain40 (dof 120)", 40, 3)):
        torch.manual_seed(0)
        model = PoseModel(ModelConfig(cell=args.cell, step_width=width)).eval()
        for p in model.parameters():
            p.requires_grad_(False)
        q = torch.randn(args.jac_rows, steps * width)
        old = _time(lambda: nine_pass(model, q, torch.float32), args.reps)  # noqa: B023
        new = _time(lambda: model.jacobian(q), args.reps)  # noqa: B023
        rev = _time(lambda: model.jacobian(q, mode="reverse"), args.reps)  # noqa: B023
        fwd = _time(lambda: model.jacobian(q, mode="forward"), args.reps)  # noqa: B023
        print(
            f"{name}, {args.jac_rows} rows, {args.cell} 24x3: nine-pass {old * 1e3:.1f} ms, "
            f"jacobian() {new * 1e3:.1f} ms (reverse {rev * 1e3:.1f}, forward {fwd * 1e3:.1f}), "
            f"speed-up {old / new:.1f}x",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cell", default="dcm")
    ap.add_argument("--joints", type=int, default=20)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--blocks", type=int, default=24)
    ap.add_argument("--cells", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=3, help="training steps profiled")
    ap.add_argument("--rows", type=int, default=20, help="operators listed")
    ap.add_argument("--jacobian", action="store_true", help="time the Jacobian instead of profiling training")
    ap.add_argument("--jac-rows", type=int, default=1000)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.jacobian:
        jacobian_timing(args)
    else:
        train_step_profile(args)


if __name__ == "__main__":
    main()
