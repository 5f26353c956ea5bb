"""Latency of the pixel-wise grasp networks (GR-ConvNet, GG-CNN and the seed networks 000-003):
one frame (batch 1, 3 event channels unless --channels) in, four maps out, side by side in one
run on PyTorch eager fp32 (channels-last where it is faster) and on ONNX Runtime fp32 (the
exported graph, as ``evgrasp export`` writes it), at 224 x 224 (the goal: <= 30 ms on 2 cores)
and at each paper's own input size.

    .venv/bin/python tools/bench_grasp_nets.py                 # every network, ~5 min
    .venv/bin/python tools/bench_grasp_nets.py --models tdmagnet aagdn --repeat 20

Run it alone on the machine: another busy process on a 2-core machine inflates every figure
3-5x. Prints a Markdown table (median and 90th percentile in ms, parameters, GMAC) for
BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import logging
import warnings

import torch

from evgrasp.experiments.latency import timed
from evgrasp.hardware import machine_line
from evgrasp.models.grasp import (
    MAP_KEYS,
    PIXEL_MODELS,
    TupleOutputs,
    build_pixel_model,
    default_input_size,
    model_stride,
)
from evgrasp.utils import usable_cores


def macs(net: torch.nn.Module, x: torch.Tensor) -> float:
    """Multiply-accumulates of one forward (convolutions, transposed convolutions, linear
    layers and matrix products), counted with torch's FLOP counter; GMAC."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter, torch.inference_mode():
        net(x)
    return counter.get_total_flops() / 2e9


def onnx_session(net: torch.nn.Module, x: torch.Tensor, threads: int):
    import onnx
    import onnxruntime as ort

    buf = io.BytesIO()
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(TupleOutputs(net), (x,), buf, dynamo=False, input_names=["frames"],
                          output_names=list(MAP_KEYS))
    model = onnx.load_from_string(buf.getvalue())
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(model.SerializeToString(), opts,
                                providers=["CPUExecutionProvider"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", default=list(PIXEL_MODELS))
    p.add_argument("--channels", type=int, default=3)
    p.add_argument("--repeat", type=int, default=30)
    p.add_argument("--threads", type=int, default=usable_cores())
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    print(machine_line() + f"; {a.threads} threads")
    print()
    print("| network | input | parameters | GMAC | PyTorch fp32 median / p90 ms | "
          "channels-last | ONNX Runtime fp32 median / p90 ms |")
    print("|---|---|---|---|---|---|---|")
    for name in a.models:
        torch.manual_seed(0)
        sizes = [224, default_input_size(name)[0]]
        for size in dict.fromkeys(s for s in sizes if s % model_stride(name) == 0):
            net = build_pixel_model(name, a.channels).eval()
            x = torch.rand(1, a.channels, size, size)
            params = sum(t.numel() for t in net.parameters())
            gmac = macs(net, x)
            try:  # weights other than 4-D (position tables, 1-D convolutions) cannot convert
                cl_net = copy.deepcopy(net).to(memory_format=torch.channels_last)
            except RuntimeError:
                cl_net = None
            xc = x.to(memory_format=torch.channels_last)
            with torch.inference_mode():
                eager = timed(lambda net=net, x=x: net(x), a.repeat)
                cl = (timed(lambda cl_net=cl_net, xc=xc: cl_net(xc), a.repeat)
                      if cl_net is not None else None)
            session = onnx_session(net, x, a.threads)
            feed = {"frames": x.numpy()}
            ort_t = timed(lambda session=session, feed=feed: session.run(None, feed), a.repeat)
            print(f"| {name} | {size} x {size} | {params:,} | {gmac:.2f} | {eager[0]:.1f} / "
                  f"{eager[1]:.1f} | {f'{cl[0]:.1f} / {cl[1]:.1f}' if cl else '–'} | {ort_t[0]:.1f} / "
                  f"{ort_t[1]:.1f} |", flush=True)


if __name__ == "__main__":
    main()
