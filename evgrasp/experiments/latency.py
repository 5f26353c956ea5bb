"""CPU latency of the pixel-wise grasp networks for the grasp-nets report: one frame (batch 1)
through the network at its paper's input size, PyTorch eager fp32, random weights (the time
does not depend on them), measured once per experiment folder and kept in ``latency.json``."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from evgrasp.utils import atomic_output


def timed(fn: Callable[[], object], repeat: int, warmup: int = 3) -> tuple[float, float]:
    """Median and 90th percentile (ms) of the wall time of ``fn()`` after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return float(np.median(times)), float(np.percentile(times, 90))


def pixel_latency(name: str, in_channels: int = 3, repeat: int = 10) -> dict[str, Any]:
    """``{"input": side, "median_ms", "p90_ms", "threads"}`` of network ``name`` at its paper's
    square input (GR-ConvNet, TDMAG-Net, LGAR-Net2, ODGNet 224; AAGDN 320)."""
    import torch

    from evgrasp.models.grasp import build_pixel_model, default_input_size

    side = default_input_size(name)[0]
    torch.manual_seed(0)
    net = build_pixel_model(name, in_channels).eval()
    x = torch.rand(1, in_channels, side, side)
    with torch.inference_mode():
        median, p90 = timed(lambda: net(x), repeat)
    return {"input": side, "median_ms": round(median, 1), "p90_ms": round(p90, 1),
            "threads": torch.get_num_threads()}


def cached_latencies(folder: Path, models: Iterable[str], in_channels: int = 3
                     ) -> dict[str, dict[str, Any]]:
    """The latencies of ``models`` from ``folder/latency.json``, measuring (and adding) the
    missing ones; each entry names the machine it was measured on."""
    from evgrasp.hardware import machine_line

    path = Path(folder) / "latency.json"
    try:
        known = json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):
        known = {}
    missing = [m for m in models if m not in known]
    for model in missing:
        known[model] = {**pixel_latency(model, in_channels), "machine": machine_line()}
    if missing:
        with atomic_output(path, force=True) as tmp:
            tmp.write_text(json.dumps(known, indent=1) + "\n")
    return known
