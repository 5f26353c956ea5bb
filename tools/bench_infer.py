"""Inference speed of CSA-AIncepNet on the CPU: per-window latency (encode + inference, batch 1)
for PyTorch eager fp32, PyTorch bf16 + channels-last, ONNX Runtime and (when installed) OpenVINO
fp32 / bf16, throughput at batch 16 and 64, and the compute limit from the model's FLOPs and the
CPU's measured matmul peak.

    .venv/bin/python tools/bench_infer.py [--threads 2] [--sizes 224,96] [--repeats 60]

Windows are the 20 ms windows of a real DAVIS346 recording (the optional test data of
docs/development.md), each pushed through a StreamEncoder and then predicted, timed end to end:
back to back, and paced at one window per 20 ms as a camera delivers them. Prints a Markdown
table.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evgrasp.encode import EncoderConfig, StreamEncoder  # noqa: E402
from evgrasp.hardware import cpu_info, installed, machine_line, resolve_inference  # noqa: E402
from evgrasp.inference import ModelSpec, Predictor, TorchBackend, preprocess  # noqa: E402
from evgrasp.inference.onnx_export import export_onnx  # noqa: E402
from evgrasp.inference.onnx_runtime import OnnxBackend  # noqa: E402
from evgrasp.inference.openvino_runtime import OpenVinoBackend  # noqa: E402
from evgrasp.io import read_events  # noqa: E402
from evgrasp.models import build_model  # noqa: E402

RECORDING = ROOT.parent / "shared" / "data" / "davis346_aestream.aedat4"
NUM_CLASSES = 91  # E-Grasp


def matmul_peak(dtype: torch.dtype, n: int = 2048, seconds: float = 1.5) -> float:
    """Practical peak GFLOP/s: a large square matmul, best of repeated runs. On a CPU without
    bf16 units a bf16 matmul is emulated (one 2048^3 product took over 30 s on an AVX2 EPYC),
    so there the bf16 paths are judged against the fp32 peak, which is what runs them."""
    if dtype == torch.bfloat16 and not cpu_info().native_bf16:
        dtype = torch.float32
    a, b = torch.rand(n, n).to(dtype), torch.rand(n, n).to(dtype)
    a @ b
    best, end = float("inf"), time.perf_counter() + seconds
    while time.perf_counter() < end:
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def memory_bandwidth(mb: int = 256, repeats: int = 5) -> float:
    """Practical memory bandwidth in GB/s: the best copy of a large array (read + write)."""
    src = np.ones(mb << 17, np.float64)  # mb MiB
    dst = np.empty_like(src)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - t)
    return 2 * src.nbytes / best / 1e9


def roofline_ms(net: torch.nn.Module, input_size: tuple[int, int], peak: float,
                bandwidth: float, dense_bytes_per_weight: int = 4) -> float:
    """A per-layer roofline at batch 1: each conv and dense layer takes the longer of its FLOPs
    at ``peak`` and its weights read once at ``bandwidth`` (activations assumed in cache).

    The dense layers after the flatten are memory-bound at batch 1 (2 FLOPs per weight read),
    which a FLOP-only limit cannot see."""
    times: list[float] = []

    def hook(module, inputs, output):
        w = module.weight
        if isinstance(module, torch.nn.Linear):
            flops, nbytes = 2 * w.numel(), w.numel() * dense_bytes_per_weight
        else:
            flops = 2 * w.numel() * output.shape[-1] * output.shape[-2]
            nbytes = w.numel() * 4
        times.append(max(flops / (peak * 1e9), nbytes / (bandwidth * 1e9)))

    layers = [m for m in net.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    handles = [m.register_forward_hook(hook) for m in layers]
    with torch.inference_mode():
        net(torch.zeros(1, 3, *input_size))
    for h in handles:
        h.remove()
    return sum(times) * 1e3


def model_flops(net: torch.nn.Module, input_size: tuple[int, int]) -> float:
    """FLOPs (2 per multiply-add) of one frame, counted by torch.utils.flop_counter."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter, torch.inference_mode():
        net(torch.zeros(1, 3, *input_size))
    return float(counter.get_total_flops())


def windows_of_recording() -> list:
    """The recording cut at 20 ms window ends: pushing piece k closes window k."""
    events = read_events(RECORDING)
    t0 = int(events.t[0])
    ends = np.arange(t0 + 20_000, int(events.t[-1]) + 1, 20_000)
    cuts = np.searchsorted(events.t, ends)
    return [events[int(a):int(b)] for a, b in zip([0, *cuts[:-1]], cuts, strict=True)], events


def latency(predictor: Predictor, pieces: list, sensor_size, repeats: int,
            period_s: float = 0.0) -> np.ndarray:
    """Milliseconds per window for encode (StreamEncoder.push) + preprocess + inference.

    Back to back, or with ``period_s`` one window every ``period_s`` (the camera's pace):
    between windows the inference threads then idle, as in ``evgrasp stream``, and waking them
    costs time on this VM that a back-to-back loop never sees.
    One path at a time: interleaving paths window by window makes PyTorch's and ONNX Runtime's
    spinning thread pools fight over the cores and slows every path 1.5-3x."""
    cfg = EncoderConfig()
    out: list[float] = []
    tick = time.perf_counter()
    while len(out) < repeats + 2:
        enc = StreamEncoder(cfg, sensor_size)
        for piece in pieces:
            if period_s:
                tick += period_s
                delay = tick - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            t = time.perf_counter()
            frames, _, _ = enc.push(piece)
            if len(frames):
                predictor.predict_frames(frames[-1:], sensor_size=sensor_size)
                out.append((time.perf_counter() - t) * 1e3)
    return np.asarray(out[2:])  # the first windows include one-off allocation


def encode_only(pieces: list, sensor_size, repeats: int) -> np.ndarray:
    out = []
    while len(out) < repeats:
        enc = StreamEncoder(EncoderConfig(), sensor_size)
        for piece in pieces:
            t = time.perf_counter()
            enc.push(piece)
            out.append((time.perf_counter() - t) * 1e3)
    return np.asarray(out[2:])


def preprocess_ms(sensor_size, size: int, n: int = 100) -> float:
    """Median milliseconds of one frame's preprocessing (after a warm-up call)."""
    frame = np.random.default_rng(0).integers(0, 255, (1, 3, sensor_size[1], sensor_size[0]),
                                              dtype=np.uint8)
    preprocess(frame, (size, size))
    times = []
    for _ in range(n):
        t = time.perf_counter()
        preprocess(frame, (size, size))
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3


def throughput(backend, input_size, batch: int, seconds: float = 3.0) -> float:
    """Frames per second of inference alone on preprocessed batches."""
    x = np.random.default_rng(0).random((batch, 3, *input_size), dtype=np.float32)
    backend(x)
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds or n == 0:
        backend(x)
        n += batch
    return n / (time.perf_counter() - start)


def openvino_installed() -> bool:
    try:
        import openvino  # noqa: F401
    except ImportError:
        print("(OpenVINO not installed: pip install 'evgrasp[openvino]' for its rows)",
              file=sys.stderr)
        return False
    return True


def demo_input_size() -> tuple[int, int] | None:
    path = ROOT / "configs" / "demo.yaml"
    if not path.is_file():
        return None
    import yaml

    size = (yaml.safe_load(path.read_text()).get("model") or {}).get("input_size")
    return (int(size[0]), int(size[1])) if size else None


#: the bench's row for each (runtime, precision) that ``auto`` can pick
AUTO_ROWS = {("torch", "fp32"): "PyTorch eager fp32",
             ("torch", "bf16"): "PyTorch bf16 + channels-last",
             ("onnxruntime", "fp32"): "ONNX Runtime fp32",
             ("openvino", "fp32"): "OpenVINO fp32 (`--runtime openvino`)",
             ("openvino", "bf16"): "OpenVINO bf16 (`--runtime openvino --precision bf16`)"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sizes", default=None, help="comma list of square input sizes "
                    "(default: 224 and the demo config's)")
    ap.add_argument("--repeats", type=int, default=60, help="timed windows per path")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sizes = [(224, 224)]
    if args.sizes:
        sizes = [(int(s), int(s)) for s in args.sizes.split(",")]
    elif demo_input_size() and demo_input_size() != (224, 224):
        sizes.append(demo_input_size())

    pieces, events = windows_of_recording()
    sensor = events.sensor_size
    load = os.getloadavg()
    peak32 = matmul_peak(torch.float32)
    peak16 = matmul_peak(torch.bfloat16) if cpu_info().native_bf16 else peak32
    bandwidth = memory_bandwidth()
    print(f"{machine_line()}; {args.threads} threads; load average before the run "
          f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}")
    bf16_note = "" if cpu_info().native_bf16 else " (no bf16 units: the fp32 peak)"
    print(f"Matmul peak at the start (2048^2, best run): fp32 {peak32:.0f} GFLOP/s, "
          f"bf16 {peak16:.0f} GFLOP/s{bf16_note}; "
          f"memory bandwidth (256 MiB copy, best of 5): {bandwidth:.1f} GB/s")
    print(f"Windows: 20 ms windows of {RECORDING.name} ({len(events) / len(pieces):.0f} events "
          f"per window), encoded frequency+SAE+LIF at {sensor[0]}x{sensor[1]}\n")
    print("| input | path | latency median (ms) | latency p99 (ms) | paced median (ms) | "
          "paced p99 (ms) | batch 16 (frames/s) | batch 64 (frames/s) | GFLOP/frame | "
          "compute limit (ms) | median / limit | roofline limit (ms) | median / roofline | "
          "peak next to it (GFLOP/s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    summaries: list[str] = []
    with_openvino = openvino_installed()
    with tempfile.TemporaryDirectory() as tmp:
        for size in sizes:
            torch.manual_seed(0)
            net = build_model("csa_aincepnet", NUM_CLASSES, 3, size).eval()
            flops = model_flops(net, size)
            spec = ModelSpec("csa_aincepnet", NUM_CLASSES,
                             tuple(f"c{i}" for i in range(NUM_CLASSES)), 3, size, sensor,
                             EncoderConfig().to_attrs())
            onnx_path = Path(tmp) / f"m{size[0]}.onnx"
            export_onnx(spec, net, onnx_path)
            int8_path = Path(tmp) / f"m{size[0]}_int8.onnx"
            export_onnx(spec, net, int8_path, int8_dense=True)
            paths = [("PyTorch eager fp32", TorchBackend(net), torch.float32),
                     ("PyTorch bf16 + channels-last",
                      TorchBackend(build_model("csa_aincepnet", NUM_CLASSES, 3, size).eval(),
                                   "bf16", channels_last=True), torch.bfloat16),
                     ("ONNX Runtime fp32", OnnxBackend(onnx_path, threads=args.threads),
                      torch.float32),
                     ("ONNX Runtime fp32, int8 dense (`--int8-dense`)",
                      OnnxBackend(int8_path, threads=args.threads), torch.float32)]
            if with_openvino:
                paths += [("OpenVINO fp32 (`--runtime openvino`)",
                           OpenVinoBackend(onnx_path, args.threads, "fp32"), torch.float32),
                          ("OpenVINO bf16 (`--runtime openvino --precision bf16`)",
                           OpenVinoBackend(onnx_path, args.threads, "bf16"), torch.bfloat16)]
            dense_bytes = {"ONNX Runtime fp32, int8 dense (`--int8-dense`)": 1,
                           "PyTorch bf16 + channels-last": 2,
                           "OpenVINO bf16 (`--runtime openvino --precision bf16`)": 2}
            fp32_peaks, results = [], []
            for name, backend, dtype in paths:
                # the limit is measured next to the path it judges: this VM's speed drifts by
                # up to 2x within minutes, which a peak taken once per run would not follow
                peak = matmul_peak(dtype, seconds=1.0)
                lat = latency(Predictor(spec, backend), pieces, sensor, args.repeats)
                paced = latency(Predictor(spec, backend), pieces, sensor, args.repeats,
                                period_s=0.02)
                peak = max(peak, matmul_peak(dtype, seconds=1.0))
                if dtype == torch.float32:
                    fp32_peaks.append(peak)
                tp = [throughput(backend, size, b) for b in (16, 64)]
                limit = flops / (peak * 1e9) * 1e3
                roof = roofline_ms(net, size, peak, bandwidth, dense_bytes.get(name, 4))
                med = float(np.median(lat))
                print(f"| {size[0]}x{size[1]} | {name} | {med:.1f} | "
                      f"{np.percentile(lat, 99):.1f} | {np.median(paced):.1f} | "
                      f"{np.percentile(paced, 99):.1f} | {tp[0]:.0f} | {tp[1]:.0f} | "
                      f"{flops / 1e9:.2f} | {limit:.1f} | {med / limit:.1f}x | {roof:.1f} | "
                      f"{med / roof:.1f}x | {peak:.0f} |", flush=True)
                results.append((med, name, med / limit, float(np.median(paced))))
            med, name, ratio, paced_med = min(results)
            fp32_limit = flops / (max(fp32_peaks) * 1e9) * 1e3
            summaries.append(f"{size[0]}x{size[1]}: fastest {name}, {med:.1f} ms median "
                             f"({paced_med:.1f} paced) = {ratio:.1f}x the FLOP limit at its own "
                             f"precision's peak, {med / fp32_limit:.1f}x the fp32 FLOP limit "
                             f"({fp32_limit:.1f} ms)")
            by_name = {n: m for m, n, _, _ in results}
            for kind, is_onnx in (("a .ckpt", False), ("a .onnx", True)):
                rt, prec = resolve_inference("auto", "auto", is_onnx, cpu_info(), with_openvino,
                                             installed("onnxruntime", "onnx"))
                row = AUTO_ROWS.get((rt.value, prec.value))
                if row in by_name:
                    summaries.append(f"{size[0]}x{size[1]}: `--runtime auto --precision auto` "
                                     f"with {kind} runs {row}: {by_name[row]:.1f} ms, "
                                     f"{by_name[row] / med:.2f}x the fastest path")
    enc_ms = encode_only(pieces, sensor, args.repeats)
    print(f"\nEncode alone (StreamEncoder.push of one window's events): median "
          f"{np.median(enc_ms):.2f} ms, p99 {np.percentile(enc_ms, 99):.2f} ms; preprocessing "
          "(resize + scale to the input, median): "
          + ", ".join(f"{h}x{w} {preprocess_ms(sensor, h):.2f} ms" for h, w in sizes))
    print("\n" + "\n".join(summaries))
    return 0


if __name__ == "__main__":
    sys.exit(main())
