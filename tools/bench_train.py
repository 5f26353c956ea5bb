"""Training throughput of CSA-AIncepNet on this CPU, and the data module's loading rate.

Prints a Markdown table: images/s of a full training step (forward, loss, backward, Adam) in
fp32 and bf16 autocast (what ``--trainer.precision bf16-mixed`` does), each with the default and
the channels-last memory layout, at the demo's input size and at 224 x 224; then the rate at which
GraspDataModule's train loader (default workers) delivers frames read from an HDF5 file of
346 x 260 frames, next to the fp32 training rate at the same size.

    .venv/bin/python tools/bench_train.py [--sizes 64 224] [--batch 16] [--steps 8]
"""

from __future__ import annotations

import argparse
import inspect
import tempfile
import time
from pathlib import Path

import torch

from evgrasp.data import GraspDataModule
from evgrasp.data.toy import write_toy_frames
from evgrasp.hardware import machine_line
from evgrasp.training import GraspModule, grasp_loss


def train_rate(size: int, batch: int, steps: int, bf16: bool, channels_last: bool,
               num_classes: int = 10) -> float:
    """Images/s of training steps (after two warm-up steps)."""
    torch.manual_seed(0)
    module = GraspModule(num_classes=num_classes, input_size=(size, size), channels_last=channels_last)
    opt = module.configure_optimizers()
    x = torch.rand(batch, 3, size, size)
    y = torch.randint(0, num_classes, (batch,))
    boxes = torch.rand(batch, 1, 4).sort(dim=-1).values[:, :, [0, 1, 2, 3]]

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            logits, box = module(x)
            loss, _, _ = grasp_loss(logits, box, y, boxes)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(2):
        step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return steps * batch / (time.perf_counter() - t0)


def load_rate(path: Path, size: int, batch: int, n_batches: int,
              cache: bool = False) -> tuple[float, int]:
    """Images/s delivered by the train loader: the data module's default workers reading HDF5,
    or (``cache``) frames held in memory with no workers, as configs/demo.yaml trains."""
    workers = 0 if cache else inspect.signature(GraspDataModule).parameters["num_workers"].default
    dm = GraspDataModule([str(path)], input_size=(size, size), batch_size=batch, val_fraction=0.05,
                         test_fraction=0.05, num_workers=workers, cache=cache)
    dm.dataset("train")  # filling the cache is a one-off before training, not counted
    loader = dm.train_dataloader()
    it = iter(loader)
    next(it)  # worker start-up is not counted
    n, t0 = 0, time.perf_counter()
    for _ in range(n_batches):
        try:
            n += next(it)["image"].shape[0]
        except StopIteration:
            it = iter(loader)
    return n / (time.perf_counter() - t0), workers


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 224],
                    help="square input sizes (default: the demo's 64 and the paper's 224)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=3,
                    help="best of N runs per setting (the CPU may be shared)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"{machine_line()}, "
          f"{torch.get_num_threads()} threads, batch {args.batch}\n")
    print("| input | precision | layout | train images/s |")
    print("|---|---|---|---|")
    fp32, best = {}, {}
    for size in args.sizes:
        for bf16 in (False, True):
            for cl in (False, True):
                rate = max(train_rate(size, args.batch, args.steps, bf16, cl)
                           for _ in range(args.repeat))
                if not bf16 and not cl:
                    fp32[size] = rate
                best[size] = max(best.get(size, 0.0), rate)
                print(f"| {size}x{size} | {'bf16-mixed' if bf16 else 'fp32'} | "
                      f"{'channels-last' if cl else 'NCHW'} | {rate:.1f} |", flush=True)
    print("\n| input | loader | loader images/s | fp32 train images/s | ratio | fastest train "
          "images/s | ratio |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.h5"
        write_toy_frames(path, n_frames=512, classes=[f"obj{i}" for i in range(10)],
                         sensor_size=(346, 260), n_unlabelled=0)
        for size in args.sizes:
            for cache in (False, True):
                rate, workers = max(load_rate(path, size, args.batch, n_batches=24, cache=cache)
                                    for _ in range(args.repeat))
                kind = ("in memory (`cache`, the default up to 1 GiB), 0 workers" if cache
                        else f"HDF5 (`cache=False`), {workers} workers")
                print(f"| {size}x{size} | {kind} | {rate:.0f} | {fp32[size]:.1f} | "
                      f"{rate / fp32[size]:.1f}x | {best[size]:.1f} | {rate / best[size]:.1f}x |",
                      flush=True)


if __name__ == "__main__":
    main()
