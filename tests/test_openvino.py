"""``--runtime openvino``: the exported ONNX file run by OpenVINO, fp32 and bf16."""

from __future__ import annotations

import csv
import io
import json

import h5py
import numpy as np
import pytest
from conftest import assert_clean_error, run_cli

from evgrasp.errors import EvgraspError
from evgrasp.inference import Predictor
from evgrasp.inference.onnx_export import TOLERANCE

ov = pytest.importorskip("openvino")


@pytest.fixture(scope="module")
def exported(exported_onnx):
    return exported_onnx[0]


@pytest.fixture(scope="module")
def frames(infer_data):
    with h5py.File(infer_data["frames"]) as f:
        return f["frames"][:]


def _has_bf16_units() -> bool:
    return "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


def test_openvino_fp32_agrees_with_pytorch_like_onnx_runtime(exported, infer_data, frames):
    ref = Predictor.from_checkpoint(infer_data["ckpt"]).predict_frames(frames)
    p = Predictor.from_checkpoint(exported, runtime="openvino", threads=2)
    assert p.backend.name == "openvino-fp32" and p.backend.threads == 2
    assert p.spec == Predictor.from_checkpoint(infer_data["ckpt"]).spec  # metadata read by OV
    for batch_size in (1, 5, 64):  # the dynamic batch axis
        got = p.predict_frames(frames, batch_size=batch_size)
        np.testing.assert_array_equal(got.class_id, ref.class_id)
        np.testing.assert_allclose(got.prob, ref.prob, atol=TOLERANCE)
        np.testing.assert_allclose(got.box / 346, ref.box / 346, atol=TOLERANCE)


def test_openvino_bf16_stays_within_bf16_rounding(exported, infer_data, frames):
    """Same tolerance as PyTorch's bf16 path (docs/inference.md): probabilities 0.05, boxes 3 % of 346."""
    a = Predictor.from_checkpoint(infer_data["ckpt"]).predict_frames(frames)
    b = Predictor.from_checkpoint(exported, runtime="openvino",
                                  precision="bf16").predict_frames(frames)
    clear = a.prob > 0.9
    np.testing.assert_array_equal(a.class_id[clear], b.class_id[clear])
    np.testing.assert_allclose(b.prob, a.prob, atol=0.05)
    np.testing.assert_allclose(b.box, a.box, atol=0.03 * 346)
    if _has_bf16_units():  # elsewhere OpenVINO falls back to fp32 (with our warning)
        assert np.abs(b.box - a.box).max() > TOLERANCE * 346  # it did run in bf16


def test_cli_predict_and_stream_with_openvino(exported, infer_data, frames):
    proc = run_cli("predict", exported, infer_data["frames"], "--runtime", "openvino",
                   "--precision", "bf16", "--quiet", check=True)
    rows = list(csv.DictReader(io.StringIO(proc.stdout)))
    ref = Predictor.from_checkpoint(infer_data["ckpt"]).predict_frames(frames)
    assert len(rows) == len(frames) == 26
    assert np.mean([r["class"] == ref.class_name(i) for i, r in enumerate(rows)]) >= 0.9
    proc = run_cli("stream", infer_data["recording"], exported, "--runtime", "openvino",
                   "--as-fast-as-possible", "--json", "--max-windows", "6", check=True)
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(lines) == 7 and lines[-1]["summary"]["dropped"] == 0
    assert all(r["class"] in ("cup", "pen") for r in lines[:-1])


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_a_checkpoint_runs_with_openvino_converted_in_memory(infer_data, frames, precision):
    """No export step: the checkpoint's network goes through openvino.convert_model."""
    ref = Predictor.from_checkpoint(infer_data["ckpt"]).predict_frames(frames)
    p = Predictor.from_checkpoint(infer_data["ckpt"], runtime="openvino", precision=precision)
    assert p.backend.name == f"openvino-{precision}"
    assert p.spec == Predictor.from_checkpoint(infer_data["ckpt"]).spec
    atol = TOLERANCE if precision == "fp32" else 0.05
    for batch_size in (1, 5, 64):
        got = p.predict_frames(frames, batch_size=batch_size)
        np.testing.assert_allclose(got.prob, ref.prob, atol=atol)
        np.testing.assert_allclose(got.box / 346, ref.box / 346, atol=atol if atol < 0.03 else 0.03)
        clear = ref.prob > 0.9
        np.testing.assert_array_equal(got.class_id[clear], ref.class_id[clear])


def test_runtime_and_model_kind_must_fit(exported, infer_data):
    assert_clean_error(run_cli("predict", infer_data["ckpt"], infer_data["frames"],
                               "--runtime", "onnxruntime", "--precision", "bf16"),
                       "ONNX Runtime runs fp32 only")
    assert_clean_error(run_cli("predict", exported, infer_data["frames"], "--precision", "bf16",
                               "--runtime", "onnxruntime"),
                       "ONNX Runtime runs fp32 only", "--runtime openvino")
    assert_clean_error(run_cli("predict", exported, infer_data["frames"], "--runtime", "torch"),
                       "runs with onnxruntime or openvino")
    assert_clean_error(run_cli("predict", exported, infer_data["frames"], "--runtime", "tvm"),
                       "--runtime")


def test_an_unknown_openvino_precision_is_refused(exported):
    """(Foreign, truncated and tampered files: test_export_onnx, for both ONNX runtimes.)"""
    from evgrasp.inference.openvino_runtime import OpenVinoBackend

    with pytest.raises(EvgraspError, match="precision must be one of fp32, bf16"):
        OpenVinoBackend(exported, precision="int4")


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_an_onnx_model_runs_without_importing_pytorch(exported, infer_data, runtime, tmp_path):
    """docs/inference.md: .onnx files do not import PyTorch (a deployment may not have it)."""
    import subprocess
    import sys

    code = ("import sys; from evgrasp.cli import main; "
            f"rc = main(['predict', {str(exported)!r}, {str(infer_data['frames'])!r}, "
            f"'--runtime', {runtime!r}, '--quiet', '--out', {str(tmp_path / 'p.csv')!r}]); "
            "print(rc, sorted(m for m in ('torch', 'onnxruntime', 'openvino') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split(maxsplit=1)
    assert out[0] == "0" and "torch" not in out[1] and runtime in out[1]
    assert len((tmp_path / "p.csv").read_text().splitlines()) == 27


def test_bf16_on_a_cpu_without_bf16_units_is_announced(exported, frames, monkeypatch):
    """A CPU without AMX / AVX-512 BF16 (simulated at OpenVINO's boundary: what it reports)
    gets a warning that bf16 falls back to fp32; the model still loads and runs."""
    from evgrasp.inference.spec import InferenceWarning

    real = ov.Core.get_property

    def no_bf16(self, device, name, *args):
        if name == "OPTIMIZATION_CAPABILITIES":
            return [c for c in real(self, device, name) if c != "BF16"]
        return real(self, device, name, *args)

    monkeypatch.setattr(ov.Core, "get_property", no_bf16)
    with pytest.warns(InferenceWarning, match="no bf16 units; OpenVINO runs it in fp32"):
        p = Predictor.from_checkpoint(exported, runtime="openvino", precision="bf16")
    assert len(p.predict_frames(frames[:3])) == 3
