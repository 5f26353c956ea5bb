"""Safe checkpoint loading: our checkpoints load, old ones too, anything else is one clean error."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest
import torch
from conftest import assert_clean_error, run_cli
from test_infer_support import CLASSES, INPUT_SIZE, train_checkpoint

from evgrasp.errors import EvgraspError
from evgrasp.inference import InferenceWarning, Predictor
from evgrasp.inference.checkpoint import load_checkpoint, read_checkpoint


def test_spec_and_weights_come_from_the_checkpoint(infer_data):
    spec, net = load_checkpoint(infer_data["ckpt"])
    assert spec.model == "csa_aincepnet" and spec.class_names == CLASSES
    assert spec.input_size == INPUT_SIZE and spec.sensor_size == (346, 260)
    assert spec.channels == ("frequency", "sae", "lif") and spec.encoder["stride_us"] == 5_000
    assert spec.defaulted == ()
    state = torch.load(infer_data["ckpt"], weights_only=True)["state_dict"]
    for key, value in net.state_dict().items():
        assert torch.equal(value, state[f"net.{key}"]), key
    assert not net.training


def test_older_checkpoint_without_newer_fields_still_loads(infer_data, tmp_path):
    """A run whose hyperparameters lack sensor_size and class_names (written by the real
    training code, the fields removed before saving) loads with documented defaults."""
    old = train_checkpoint(infer_data["frames"], tmp_path / "old.ckpt", steps=1,
                           drop_hparams=("sensor_size", "class_names", "jaccard_thresholds"))
    hp = torch.load(old, weights_only=True)["hyper_parameters"]
    assert "sensor_size" not in hp and "class_names" not in hp
    with pytest.warns(InferenceWarning, match="lacks class_names, sensor_size"):
        p = Predictor.from_checkpoint(old)
    assert p.spec.sensor_size == (346, 260) and p.class_names == ("class_0", "class_1")
    preds = p.predict_frames(np.zeros((2, 3, 260, 346), np.uint8))
    assert len(preds) == 2 and set(preds.class_id) <= {0, 1}


def test_refuses_a_pickle_that_would_run_code(tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    bad = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"model": "csa_aincepnet"},
                "payload": Evil()}, bad)
    with pytest.raises(EvgraspError, match="refused") as err:
        read_checkpoint(bad)
    assert not marker.exists()
    assert "\n" not in str(err.value)
    with open(bad, "rb") as f:  # the file really holds that object
        assert b"pwned" in f.read()


def _corrupt(src, dst):
    data = src.read_bytes()
    dst.write_bytes(data[: len(data) // 3])
    return dst


@pytest.mark.parametrize("case", ["truncated", "text", "plain_state_dict", "unknown_model",
                                  "wrong_weights", "missing"])
def test_foreign_or_corrupt_checkpoints_are_one_clean_error(infer_data, tmp_path, case):
    path = tmp_path / f"{case}.ckpt"
    ckpt = torch.load(infer_data["ckpt"], weights_only=True)
    if case == "truncated":
        _corrupt(infer_data["ckpt"], path)
    elif case == "text":
        path.write_text("not a checkpoint\n")
    elif case == "plain_state_dict":
        torch.save(torch.nn.Linear(3, 2).state_dict(), path)
    elif case == "unknown_model":
        ckpt["hyper_parameters"]["model"] = "resnet50"
        torch.save(ckpt, path)
    elif case == "wrong_weights":
        ckpt["hyper_parameters"]["num_classes"] = 5
        ckpt["hyper_parameters"]["class_names"] = list("abcde")
        torch.save(ckpt, path)
    expect = {"truncated": "not a readable checkpoint", "text": "not a readable",
              "plain_state_dict": "not a Lightning checkpoint", "unknown_model": "unknown model",
              "wrong_weights": "has shape", "missing": "no such checkpoint"}[case]
    with pytest.raises(EvgraspError, match=expect) as err:
        load_checkpoint(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_cli_reports_a_corrupt_checkpoint_in_one_line(infer_data, tmp_path):
    bad = _corrupt(infer_data["ckpt"], tmp_path / "bad.ckpt")
    assert zipfile.is_zipfile(infer_data["ckpt"]) and not zipfile.is_zipfile(bad)
    proc = run_cli("predict", bad, infer_data["frames"])
    assert_clean_error(proc, "bad.ckpt", "not a readable checkpoint")
