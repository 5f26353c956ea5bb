"""EncoderConfig: validation and the attribute round trip of the encode contract."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

import evgrasp.encode as encode
from evgrasp.encode import EncoderConfig
from evgrasp.errors import EvgraspError


def test_defaults_and_resolved_stride():
    cfg = EncoderConfig()
    assert (cfg.window_us, cfg.stride_us, cfg.t0_us) == (20_000, 20_000, None)
    assert cfg.channels == ("frequency", "sae", "lif") and cfg.open_windows == 1
    assert EncoderConfig(window_us=20_000, stride_us=7_000).open_windows == 3
    assert EncoderConfig(channels="sae, lif").channels == ("sae", "lif")
    assert callable(encode.encode_file) and callable(encode.encode_events)


def test_attrs_round_trip_through_hdf5(tmp_path):
    cfg = EncoderConfig(window_us=10_000, stride_us=2_500, t0_us=-5, channels=("lif", "sae"),
                        lif_leak_per_ms=0.05, lif_weight=0.5, lif_threshold=0.7, lif_reset_radius=0)
    attrs = cfg.to_attrs()
    assert attrs["channels"] == ["lif", "sae"] and "t0_us" in attrs
    assert "t0_us" not in EncoderConfig().to_attrs()
    with h5py.File(tmp_path / "a.h5", "w") as f:
        f.attrs.update(attrs)
        f.attrs["width"] = 346
    with h5py.File(tmp_path / "a.h5") as f:
        assert EncoderConfig.from_attrs(dict(f.attrs)) == cfg
    assert EncoderConfig.from_attrs({"channels": np.array(["sae"], object)}).channels == ("sae",)


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"window_us": 0}, "window must be positive"),
    ({"stride_us": -1}, "stride must be positive"),
    ({"window_us": 1.5}, "whole number"),
    ({"channels": ()}, "no channel"),
    ({"channels": ("frequency", "count")}, "unknown channel 'count'"),
    ({"channels": "lif,lif"}, "twice"),
    ({"lif_leak_per_ms": -0.1}, "leak"),
    ({"lif_reset_radius": -2}, "reset radius"),
    ({"lif_threshold": float("nan")}, "finite"),
])
def test_invalid_values(kwargs, needle):
    with pytest.raises(EvgraspError, match=needle):
        EncoderConfig(**kwargs)
