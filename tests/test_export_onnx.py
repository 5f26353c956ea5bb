"""``evgrasp export``: ONNX with our metadata, dynamic batch, same outputs as PyTorch."""

from __future__ import annotations

import importlib.util
import json

import h5py
import numpy as np
import onnx
import pytest
import torch
from conftest import assert_clean_error, run_cli
from test_infer_support import CLASSES, INPUT_SIZE

from evgrasp.errors import EvgraspError
from evgrasp.inference import Predictor
from evgrasp.inference.onnx_export import TOLERANCE


@pytest.fixture(scope="module")
def exported(exported_onnx):
    out, stderr = exported_onnx
    assert "max |ONNX - PyTorch|" in stderr
    return out


def test_metadata_holds_the_data_contract(exported, infer_data):
    model = onnx.load(str(exported))
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["evgrasp_format"] == "evgrasp-grasp-1" and meta["model"] == "csa_aincepnet"
    assert json.loads(meta["class_names"]) == list(CLASSES)
    assert json.loads(meta["input_size"]) == list(INPUT_SIZE)
    assert json.loads(meta["sensor_size"]) == [346, 260]
    ckpt = torch.load(infer_data["ckpt"], weights_only=True)
    assert json.loads(meta["encoder"]) == ckpt["hyper_parameters"]["encoder"]
    dim = model.graph.input[0].type.tensor_type.shape.dim
    assert dim[0].dim_param and [d.dim_value for d in dim[1:]] == [3, *INPUT_SIZE]


def test_onnx_runtime_agrees_with_pytorch_on_real_frames(exported, infer_data):
    with h5py.File(infer_data["frames"]) as f:
        frames = f["frames"][:]
    torch_predictor = Predictor.from_checkpoint(infer_data["ckpt"])
    ref = torch_predictor.predict_frames(frames, batch_size=7)
    onx = Predictor.from_checkpoint(exported)
    assert onx.spec == torch_predictor.spec
    for batch_size in (1, 5, 64):  # dynamic batch axis
        got = onx.predict_frames(frames, batch_size=batch_size)
        np.testing.assert_array_equal(got.class_id, ref.class_id)
        np.testing.assert_allclose(got.prob, ref.prob, atol=TOLERANCE)
        np.testing.assert_allclose(got.box / 346, ref.box / 346, atol=TOLERANCE)
    assert onx.backend.threads >= 1


def test_onnx_runtime_runs_a_checkpoint_exported_in_memory(infer_data, tmp_path):
    """``--runtime onnxruntime`` on a ``.ckpt``: the same graph as ``evgrasp export``, no file."""
    with h5py.File(infer_data["frames"]) as f:
        frames = f["frames"][:]
    ref = Predictor.from_checkpoint(infer_data["ckpt"]).predict_frames(frames, batch_size=7)
    before = set(infer_data["ckpt"].parent.iterdir())
    onx = Predictor.from_checkpoint(infer_data["ckpt"], runtime="onnxruntime")
    assert onx.backend.name == "onnxruntime" and set(infer_data["ckpt"].parent.iterdir()) == before
    got = onx.predict_frames(frames, batch_size=5)
    np.testing.assert_array_equal(got.class_id, ref.class_id)
    np.testing.assert_allclose(got.prob, ref.prob, atol=TOLERANCE)
    np.testing.assert_allclose(got.box / 346, ref.box / 346, atol=TOLERANCE)
    proc = run_cli("predict", infer_data["ckpt"], infer_data["frames"], "--runtime",
                   "onnxruntime", "--out", tmp_path / "p.csv", check=True)
    assert "runtime onnxruntime" in proc.stderr


def test_predict_takes_the_onnx_file(exported, infer_data):
    proc = run_cli("predict", exported, infer_data["frames"], "--quiet", check=True)
    assert len(proc.stdout.splitlines()) == 27 and proc.stderr == ""


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.parametrize("runtime", [
    "onnxruntime",
    pytest.param("openvino", marks=pytest.mark.skipif(
        importlib.util.find_spec("openvino") is None, reason="needs evgrasp[openvino]"))])
def test_foreign_and_broken_onnx_files_are_refused(tmp_path, infer_data, exported, runtime):
    """The same refusals from both runtimes that run exported models."""
    foreign = tmp_path / "other.onnx"
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.Flatten())
    torch.onnx.export(net, (torch.zeros(1, 3, 8, 8),), str(foreign), dynamo=False)
    with pytest.raises(EvgraspError, match="not an ONNX model exported by evgrasp"):
        Predictor.from_checkpoint(foreign, runtime=runtime)
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(exported.read_bytes()[:5000])
    assert_clean_error(run_cli("predict", broken, infer_data["frames"], "--runtime", runtime),
                       "broken.onnx", "not a readable ONNX model")
    # our metadata on a graph with another input shape
    model = onnx.load(str(exported))
    model.graph.input[0].type.tensor_type.shape.dim[2].dim_value = 64
    tampered = tmp_path / "tampered.onnx"
    onnx.save(model, str(tampered))
    with pytest.raises(EvgraspError, match="does not match the metadata"):
        Predictor.from_checkpoint(tampered, runtime=runtime)


def test_export_refuses_existing_output_and_onnx_input(exported, infer_data, tmp_path, capsys):
    assert_clean_error(run_cli("export", infer_data["ckpt"], exported), "already exists")
    from evgrasp.cli import main

    assert main(["export", str(exported), str(tmp_path / "again.onnx")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "already an ONNX model" in err
    assert not (tmp_path / "again.onnx").exists()


def test_int8_dense_export_agrees_within_its_tolerance(infer_data, tmp_path):
    """--int8-dense: dense weights stored as int8, everything else as in the fp32 export."""
    from evgrasp.inference.onnx_export import INT8_TOLERANCE, QUANTIZATION_KEY

    out = tmp_path / "model_int8.onnx"
    proc = run_cli("export", infer_data["ckpt"], out, "--int8-dense", check=True)
    assert f"tolerance {INT8_TOLERANCE:g}" in proc.stderr
    model = onnx.load(str(out))
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta[QUANTIZATION_KEY] == "int8-dense" and meta["model"] == "csa_aincepnet"
    ops = {n.op_type for n in model.graph.node}
    assert "Gemm" not in ops and ops & {"MatMulInteger", "DynamicQuantizeLinear"}
    assert "Conv" in ops  # the convolutions stay fp32
    int8 = [t for t in model.graph.initializer if t.data_type == onnx.TensorProto.INT8]
    assert len(int8) >= 5  # the five dense layers of the two heads
    with h5py.File(infer_data["frames"]) as f:
        frames = f["frames"][:]
    ref = Predictor.from_checkpoint(infer_data["ckpt"]).predict_frames(frames)
    got = Predictor.from_checkpoint(out).predict_frames(frames)
    np.testing.assert_allclose(got.prob, ref.prob, atol=INT8_TOLERANCE)
    np.testing.assert_allclose(got.box / 346, ref.box / 346, atol=INT8_TOLERANCE)
    assert np.mean(got.class_id == ref.class_id) >= 0.95
