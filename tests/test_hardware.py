"""Precision and runtime chosen from the hardware's facts (injected, so every case runs here)."""

from __future__ import annotations

import pytest
import yaml
from conftest import ROOT

from evgrasp.errors import EvgraspError
from evgrasp.hardware import (
    CpuInfo,
    CudaInfo,
    cpu_info,
    read_cpu_info,
    resolve_inference,
    resolve_training_precision,
)

XEON_AMX = CpuInfo("Intel(R) Xeon(R) Platinum 8480+", frozenset(
    "fpu sse2 avx avx2 fma avx512f avx512_vnni avx512_bf16 amx_bf16 amx_tile amx_int8".split()), 2)
ZEN4 = CpuInfo("AMD EPYC 9R14", frozenset("avx2 fma avx512f avx512_bf16 avx512_vnni".split()), 2)
EPYC_AVX2 = CpuInfo("AMD EPYC", frozenset("fpu sse2 avx avx2 fma".split()), 2)
UNKNOWN = CpuInfo("arm", frozenset(), 1, detected=False)
A100 = CudaInfo("NVIDIA A100", bf16=True)
T4 = CudaInfo("Tesla T4", bf16=False)


@pytest.mark.parametrize(("accelerator", "cpu", "cuda", "expected"), [
    ("auto", XEON_AMX, None, "bf16-mixed"),
    ("auto", ZEN4, None, "bf16-mixed"),
    ("auto", EPYC_AVX2, None, "32-true"),
    ("auto", UNKNOWN, None, "32-true"),
    ("auto", EPYC_AVX2, A100, "bf16-mixed"),
    ("gpu", EPYC_AVX2, T4, "16-mixed"),
    ("cuda", XEON_AMX, T4, "16-mixed"),
    ("cpu", EPYC_AVX2, A100, "32-true"),      # a GPU in the box, training on the CPU
    ("cpu", XEON_AMX, T4, "bf16-mixed"),
    ("gpu", EPYC_AVX2, None, "32-true"),      # asked for a GPU that is not there
    ("mps", XEON_AMX, None, "32-true"),
])
def test_auto_resolves_by_hardware(accelerator, cpu, cuda, expected):
    choice = resolve_training_precision("auto", accelerator, cpu, cuda)
    assert choice.value == expected
    assert choice.reason.startswith("auto:") and not choice.emulated
    assert resolve_training_precision(None, accelerator, cpu, cuda) == choice


def test_reasons_name_the_hardware():
    assert "AMX-BF16" in resolve_training_precision("auto", "auto", XEON_AMX, None).reason
    assert "AVX512-BF16" in resolve_training_precision("auto", "auto", ZEN4, None).reason
    assert "no bf16 units" in resolve_training_precision("auto", "auto", EPYC_AVX2, None).reason
    assert "could not be read" in resolve_training_precision("auto", "auto", UNKNOWN, None).reason
    assert "A100" in resolve_training_precision("auto", "auto", EPYC_AVX2, A100).reason


@pytest.mark.parametrize("value", ["bf16-mixed", "bf16-true", "bf16"])
def test_explicit_bf16_is_kept_and_flagged_where_emulated(value):
    choice = resolve_training_precision(value, "auto", EPYC_AVX2, None)
    assert choice.value == value and choice.emulated and "emulated" in choice.reason
    assert not resolve_training_precision(value, "auto", XEON_AMX, None).emulated
    assert not resolve_training_precision(value, "gpu", EPYC_AVX2, A100).emulated
    # unreadable CPU facts: no claim either way
    assert not resolve_training_precision(value, "cpu", UNKNOWN, None).emulated


@pytest.mark.parametrize("value", ["32-true", "16-mixed", "64-true", 32, "32"])
def test_explicit_values_are_kept(value):
    assert resolve_training_precision(value, "cpu", XEON_AMX, None).value == str(value)


@pytest.mark.parametrize("value", ["bf17", "fp32", "", "Auto"])
def test_unknown_precision_is_a_clear_error(value):
    with pytest.raises(EvgraspError, match="unknown"):
        resolve_training_precision(value, "auto", EPYC_AVX2, None)


@pytest.mark.parametrize(("text", "isa", "bf16", "model"), [
    ("processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) Processor\n"
     "flags\t\t: fpu avx2 fma avx512f avx512_bf16 amx_bf16 amx_tile\n\nprocessor\t: 1\n"
     "model name\t: Intel(R) Xeon(R) Processor\nflags\t\t: fpu avx2\n",
     "AMX", True, "Intel(R) Xeon(R) Processor"),
    ("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n"
     "flags\t\t: fpu sse2 avx avx2 fma\n", "AVX2", False, "AMD EPYC"),
    ("processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd evtstrm aes bf16\n"
     "CPU implementer\t: 0x41\n", "NEON", False, None),
])
def test_cpuinfo_is_parsed(tmp_path, text, isa, bf16, model):
    path = tmp_path / "cpuinfo"
    path.write_text(text)
    info = read_cpu_info(path)
    assert info.detected and info.vector_isa == isa
    assert info.native_bf16 is bf16  # the first processor's flags count
    if model:
        assert info.model == model
    assert info.model in info.describe()


def test_unreadable_cpuinfo_means_not_detected(tmp_path):
    info = read_cpu_info(tmp_path / "missing")
    assert not info.detected and info.flags == frozenset()
    assert resolve_training_precision("auto", "auto", info, None).value == "32-true"


def test_this_machine_is_described():
    info = cpu_info()
    assert info.cores >= 1 and info.model and info.describe()


@pytest.mark.parametrize(("cpu", "onnx", "openvino", "ort", "expected"), [
    (XEON_AMX, False, True, True, ("openvino", "bf16")),
    (XEON_AMX, True, True, True, ("openvino", "bf16")),
    (XEON_AMX, False, False, True, ("torch", "bf16")),
    (XEON_AMX, True, False, True, ("onnxruntime", "fp32")),
    # a checkpoint without bf16 units: exported in memory when ONNX Runtime is there
    (EPYC_AVX2, False, True, True, ("onnxruntime", "fp32")),
    (EPYC_AVX2, False, True, False, ("torch", "fp32")),
    (EPYC_AVX2, True, True, True, ("onnxruntime", "fp32")),
    (UNKNOWN, False, True, True, ("onnxruntime", "fp32")),
    (UNKNOWN, False, True, False, ("torch", "fp32")),
    (UNKNOWN, True, False, False, ("onnxruntime", "fp32")),
])
def test_inference_auto(cpu, onnx, openvino, ort, expected):
    for runtime, precision in ((None, None), ("auto", "auto")):
        rt, prec = resolve_inference(runtime, precision, onnx, cpu, have_openvino=openvino,
                                     have_onnxruntime=ort)
        assert (rt.value, prec.value) == expected
        assert rt.reason.startswith("auto") and prec.reason.startswith("auto")


def test_inference_explicit_choices_are_kept():
    rt, prec = resolve_inference("openvino", "fp32", False, XEON_AMX, have_openvino=True)
    assert (rt.value, prec.value, rt.reason, prec.reason) == ("openvino", "fp32", "requested",
                                                              "requested")
    # an explicit precision steers auto's runtime: fp32 on an AMX CPU is not OpenVINO's bf16
    rt, prec = resolve_inference(None, "fp32", True, XEON_AMX, have_openvino=True)
    assert (rt.value, prec.value) == ("onnxruntime", "fp32")
    rt, prec = resolve_inference("torch", None, False, EPYC_AVX2, have_onnxruntime=True)
    assert (rt.value, prec.value) == ("torch", "fp32")
    # bf16 asked for on a checkpoint: not ONNX Runtime, which runs fp32 only
    rt, prec = resolve_inference(None, "bf16", False, EPYC_AVX2, have_onnxruntime=True)
    assert (rt.value, prec.value) == ("torch", "bf16")


def _precisions(node):
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "precision":
                yield value
            yield from _precisions(value)
    elif isinstance(node, list):
        for item in node:
            yield from _precisions(item)


@pytest.mark.parametrize("config", sorted((ROOT / "configs").rglob("*.yaml")),
                         ids=lambda p: str(p.relative_to(ROOT / "configs")))
def test_shipped_configs_hard_code_no_precision(config):
    values = list(_precisions(yaml.safe_load(config.read_text()) or {}))
    assert all(v == "auto" for v in values), (config, values)
