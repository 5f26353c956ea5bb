"""What this machine runs natively, and the precision and runtime chosen from it.

The facts (:class:`CpuInfo`, :class:`CudaInfo`) are read once and passed to pure functions
(:func:`resolve_training_precision`, :func:`resolve_inference`), so every choice can be tested
with the facts of another machine. bf16 is only chosen where the hardware computes it: on a CPU
without AMX-BF16 or AVX512-BF16 units PyTorch emulates it, and a training step of CSA-AIncepNet
took 8x longer than in fp32 (BENCHMARKS.md, AMD EPYC, AVX2).

Standard library only at import: ``evgrasp.cli`` loads this module before NumPy or torch.
"""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass, field
from pathlib import Path

from evgrasp.utils import usable_cores

#: values of ``trainer.precision`` besides "auto" (Lightning's names) ...
TRAINING_PRECISIONS = ("32-true", "bf16-mixed", "16-mixed", "bf16-true", "16-true", "64-true",
                       "transformer-engine", "transformer-engine-float16")
#: ... and the short forms Lightning accepts too
PRECISION_ALIASES = ("32", "16", "bf16", "64", 32, 16, 64)
#: CPU flags (as Linux names them in /proc/cpuinfo) that mean bf16 arithmetic in hardware
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


@dataclass(frozen=True)
class CpuInfo:
    """The CPU as the OS reports it; ``detected`` is False when its flags could not be read."""

    model: str
    flags: frozenset[str] = field(default_factory=frozenset)
    cores: int = 1
    machine: str = ""
    detected: bool = True

    @property
    def native_bf16(self) -> bool:
        """bf16 dot products in hardware (AMX-BF16 tiles or AVX512-BF16 instructions)."""
        return any(f in self.flags for f in BF16_CPU_FLAGS)

    @property
    def vector_isa(self) -> str:
        """The widest vector extension: ``AMX``, ``AVX-512``, ``AVX2``, ``NEON`` or ``baseline``."""
        if "amx_tile" in self.flags or "amx_bf16" in self.flags:
            return "AMX"
        if "avx512f" in self.flags:
            return "AVX-512"
        if "avx2" in self.flags:
            return "AVX2"
        if "asimd" in self.flags or self.machine in ("arm64", "aarch64"):
            return "NEON"
        return "baseline"

    def extensions(self) -> str:
        """The vector extensions that matter here, e.g. ``AVX2 FMA`` or ``AVX-512 BF16 AMX``."""
        names = [("avx2", "AVX2"), ("fma", "FMA"), ("avx512f", "AVX-512"),
                 ("avx512_vnni", "VNNI"), ("avx_vnni", "AVX-VNNI"), ("avx512_bf16", "BF16"),
                 ("amx_bf16", "AMX-BF16"), ("amx_int8", "AMX-INT8"), ("asimd", "NEON"),
                 ("bf16", "BF16")]
        found = [label for flag, label in names if flag in self.flags]
        return " ".join(dict.fromkeys(found)) or "none reported"

    def describe(self) -> str:
        """One line: model, vector extensions and usable cores (what every benchmark prints)."""
        return f"{self.model} ({self.vector_isa}: {self.extensions()}), {self.cores} usable cores"


@dataclass(frozen=True)
class CudaInfo:
    """A CUDA device: its name and whether it computes bf16 natively (Ampere and later)."""

    name: str
    bf16: bool


@dataclass(frozen=True)
class Choice:
    """A resolved setting and the reason for it (printed once, stored with the run);
    ``emulated``: bf16 asked for where the hardware emulates it (it runs, several times slower)."""

    value: str
    reason: str
    emulated: bool = False


def read_cpu_info(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> CpuInfo:
    """The CPU's model and flags from ``/proc/cpuinfo`` (Linux); elsewhere the model only."""
    cores = usable_cores()
    machine = platform.machine().lower()
    try:
        text = Path(cpuinfo).read_text(errors="replace")
    except OSError:
        return CpuInfo(platform.processor() or machine or "unknown CPU", frozenset(), cores,
                       machine, detected=False)
    model, flags = "", ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "cpu model") and not model:
            model = value.strip()
        elif key in ("flags", "features") and not flags:
            flags = value
    return CpuInfo(model or platform.processor() or machine or "unknown CPU",
                   frozenset(flags.split()), cores, machine, detected=bool(flags))


_CPU: CpuInfo | None = None


def cpu_info() -> CpuInfo:
    """This machine's :class:`CpuInfo`, read once per process."""
    global _CPU
    if _CPU is None:
        _CPU = read_cpu_info()
    return _CPU


def cuda_info() -> CudaInfo | None:
    """The first CUDA device, or None (imports torch)."""
    import torch

    if not torch.cuda.is_available():
        return None
    return CudaInfo(torch.cuda.get_device_name(0), bool(torch.cuda.is_bf16_supported()))


def resolve_training_precision(requested: str | int | None, accelerator: str,
                               cpu: CpuInfo, cuda: CudaInfo | None) -> Choice:
    """Lightning's ``precision`` for ``requested`` (``"auto"`` or None picks by hardware).

    ``accelerator`` is the trainer's (``auto`` means CUDA when there is a device). auto gives
    bf16-mixed on a CUDA device with bf16 and on CPUs with AMX-BF16 / AVX512-BF16, 16-mixed on
    older CUDA devices, 32-true otherwise. An explicit value is kept; bf16 on a CPU without bf16
    units is kept too, its reason saying that it is emulated (the caller warns).
    """
    if requested not in (None, "auto", *TRAINING_PRECISIONS, *PRECISION_ALIASES):
        from evgrasp.errors import EvgraspError

        choices = ", ".join(("auto", *TRAINING_PRECISIONS))
        raise EvgraspError(f"--trainer.precision {requested!r}: unknown (choose from {choices})")
    on_gpu = accelerator in ("cuda", "gpu") or (accelerator == "auto" and cuda is not None)
    if requested not in (None, "auto"):
        value = str(requested)
        if (not on_gpu and value.startswith("bf16") and cpu.detected and not cpu.native_bf16):
            return Choice(value, f"requested; {cpu.model} has no bf16 units ({cpu.extensions()}), "
                                 "so bf16 is emulated and slow (8x fp32 measured on AVX2)",
                          emulated=True)
        return Choice(value, "requested")
    if on_gpu:
        if cuda is None:
            return Choice("32-true", "auto: no CUDA device found for the GPU accelerator")
        if cuda.bf16:
            return Choice("bf16-mixed", f"auto: {cuda.name} computes bf16")
        return Choice("16-mixed", f"auto: {cuda.name} has no bf16, fp16 mixed precision")
    if accelerator not in ("auto", "cpu"):
        return Choice("32-true", f"auto: fp32 on the {accelerator} accelerator")
    if not cpu.detected:
        return Choice("32-true", "auto: the CPU's features could not be read, fp32")
    if cpu.native_bf16:
        units = "AMX-BF16" if "amx_bf16" in cpu.flags else "AVX512-BF16"
        return Choice("bf16-mixed", f"auto: {cpu.model} has {units} units")
    return Choice("32-true", f"auto: {cpu.model} has no bf16 units ({cpu.extensions()}), fp32")


def resolve_inference(runtime: str | None, precision: str | None, model_is_onnx: bool,
                      cpu: CpuInfo, have_openvino: bool = False,
                      have_onnxruntime: bool = False) -> tuple[Choice, Choice]:
    """(runtime, precision) for ``predict`` / ``stream`` on the CPU; ``auto`` or None picks.

    The measured order (BENCHMARKS.md, 224 x 224, batch 1): on CPUs with bf16 units OpenVINO
    bf16 is fastest (3.7-4.9 ms on the AMX Xeon, PyTorch bf16 9.3, ONNX Runtime fp32 9.9); on
    CPUs without them ONNX Runtime fp32 (31.7 ms on an AVX2 EPYC) is ahead of PyTorch fp32
    (36.3 ms), OpenVINO fp32 (55.8 ms) and every bf16 path (emulated), so there a checkpoint
    is exported to ONNX in memory when ONNX Runtime (``have_onnxruntime``: it and ``onnx``) is
    installed, and runs with PyTorch fp32 otherwise.
    """
    runtime = None if runtime == "auto" else runtime
    precision = None if precision == "auto" else precision
    if runtime is not None:
        rt = Choice(runtime, "requested")
    elif cpu.native_bf16 and have_openvino and precision in (None, "bf16"):
        rt = Choice("openvino", f"auto: {cpu.model} has bf16 units and OpenVINO is installed")
    elif model_is_onnx:
        rt = Choice("onnxruntime", "auto: an exported model on a CPU without bf16 units"
                    if not cpu.native_bf16 else "auto: an exported model")
    elif have_onnxruntime and not cpu.native_bf16 and precision in (None, "fp32"):
        rt = Choice("onnxruntime", "auto: the fastest fp32 path on a CPU without bf16 units; "
                    "the checkpoint is exported to ONNX in memory")
    else:
        rt = Choice("torch", "auto: a checkpoint")
    if precision is not None:
        return rt, Choice(precision, "requested")
    if rt.value == "onnxruntime":
        return rt, Choice("fp32", "auto: ONNX Runtime runs fp32")
    if cpu.native_bf16:
        return rt, Choice("bf16", f"auto: {cpu.model} has bf16 units")
    return rt, Choice("fp32", f"auto: {cpu.model} has no bf16 units" if cpu.detected
                      else "auto: the CPU's features could not be read")


def installed(*modules: str) -> bool:
    """Whether every one of ``modules`` can be imported (looked up, not imported)."""
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in modules)


def machine_line() -> str:
    """What every benchmark prints first: CPU, vector extensions, cores, library versions."""
    from importlib import metadata

    versions = []
    for name in ("torch", "numba", "numpy", "onnxruntime", "openvino"):
        try:
            versions.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            pass
    return f"Machine: {cpu_info().describe()} of {os.cpu_count()}; {', '.join(versions)}"
