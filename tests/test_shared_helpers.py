"""Contracts defined once (issue #21): the encoder's defaults and channel names, the progress bar,
the picture writer of ``show`` and ``predict --render``, the shared command-line flags."""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys

import cv2
import numpy as np
import pytest

from evgrasp.cli import build_parser
from evgrasp.cli.encode import ms_to_us
from evgrasp.encode.config import EncoderConfig
from evgrasp.errors import EvgraspError
from evgrasp.utils import NoProgress, progress
from evgrasp.video import VIDEO_CODECS, FrameWriter, is_video


def _help(*argv: str) -> str:
    parser = build_parser(argv[0])
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return " ".join(sub.choices[argv[0]].format_help().split())


def _encoder_config(args: argparse.Namespace) -> EncoderConfig:
    """The EncoderConfig that ``cmd_encode`` builds from parsed options."""
    return EncoderConfig(window_us=ms_to_us("--window-ms", args.window_ms),
                         stride_us=ms_to_us("--stride-ms", args.stride_ms), t0_us=args.start_us,
                         channels=args.channels, lif_leak_per_ms=args.lif_leak,
                         lif_weight=args.lif_weight, lif_threshold=args.lif_threshold,
                         lif_reset_radius=args.lif_reset_radius)


def test_encode_options_default_to_encoder_config():
    args = build_parser("encode").parse_args(["encode", "in.aedat4", "out.h5"])
    assert _encoder_config(args) == EncoderConfig()
    text = _help("encode")
    for needle in ("window length (default 20)", "(default frequency,sae,lif)",
                   "(default 0.02)", "LIF input weight (default 1)", "threshold (default 1.2)",
                   "(default 2: a 5 x 5 square)", "end (default 20)", "default 1000000"):
        assert needle in text, needle


def test_changing_a_default_in_encoder_config_changes_the_cli_and_its_help(monkeypatch):
    by_name = {f.name: f for f in dataclasses.fields(EncoderConfig)}
    monkeypatch.setattr(by_name["window_us"], "default", 33_000)
    monkeypatch.setattr(by_name["lif_threshold"], "default", 0.75)
    monkeypatch.setattr(by_name["lif_reset_radius"], "default", 3)
    monkeypatch.setattr(by_name["channels"], "default", ("sae", "lif"))
    args = build_parser("encode").parse_args(["encode", "in.aedat4", "out.h5"])
    assert (args.window_ms, args.lif_threshold, args.lif_reset_radius, args.channels) \
        == (33.0, 0.75, 3, "sae,lif")
    text = _help("encode")
    for needle in ("window length (default 33)", "threshold (default 0.75)",
                   "(default 3: a 7 x 7 square)", "(default sae,lif)"):
        assert needle in text, needle


def test_channel_names_are_defined_once_and_cost_no_heavy_import():
    from evgrasp.channels import CHANNELS
    from evgrasp.data import toy
    from evgrasp.encode import config
    from evgrasp.inference import spec

    assert config.CHANNELS is CHANNELS and toy.CHANNELS is CHANNELS
    assert spec.DEFAULT_CHANNELS is CHANNELS and EncoderConfig().channels == CHANNELS
    code = ("import sys, evgrasp.channels; "
            "print(sorted(m for m in ('numpy', 'numba', 'h5py', 'torch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_progress_is_a_tqdm_bar_on_stderr_or_nothing(capsys):
    with progress(7, unit="frame", desc="show", enabled=False) as bar:
        assert isinstance(bar, NoProgress)
        bar.update(3)
    assert capsys.readouterr() == ("", "")
    with progress(7, unit="frame", desc="show") as bar:
        bar.update(7)
    out, err = capsys.readouterr()
    assert out == "" and "show: 100%" in err and "7/7" in err and "frame/s" in err
    with progress(unit="ev", desc="encode", unit_scale=True) as bar:
        bar.update(2_500_000)
    assert "encode: 2.50Mev" in capsys.readouterr().err


def _image(value: int, size=(40, 30)) -> np.ndarray:
    return np.full((size[1], size[0], 3), value, np.uint8)


def test_frame_writer_pngs_appear_only_when_complete(tmp_path):
    out = tmp_path / "pngs"
    with FrameWriter(out, fps=10) as writer:
        writer.write(_image(10), index=4)
        writer.write(_image(20))
        assert not out.exists()
    assert sorted(p.name for p in out.iterdir()) == ["frame_000001.png", "frame_000004.png"]
    assert cv2.imread(str(out / "frame_000004.png"))[0, 0, 0] == 10
    with pytest.raises(EvgraspError, match="already exists"):
        FrameWriter(out, fps=10)
    with FrameWriter(out, fps=10, force=True) as writer:  # a folder with files is replaced
        writer.write(_image(30))
    assert [p.name for p in out.iterdir()] == ["frame_000000.png"]
    with pytest.raises(RuntimeError), FrameWriter(tmp_path / "failed", fps=10) as writer:
        writer.write(_image(40))
        raise RuntimeError
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pngs"]  # no temporary left


@pytest.mark.parametrize("ext", list(VIDEO_CODECS))
def test_frame_writer_videos_by_extension(tmp_path, ext):
    out = tmp_path / f"v{ext}"
    assert is_video(out) and is_video(out.with_suffix(ext.upper()))
    with FrameWriter(out, fps=25) as writer:
        for i in range(6):
            writer.write(_image(40 * i))
        assert not out.exists()
    cap = cv2.VideoCapture(str(out))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 6 and cap.get(cv2.CAP_PROP_FPS) == pytest.approx(25)
    assert [p.name for p in tmp_path.iterdir()] == [out.name]


def test_force_replaces_a_folder_only_with_a_folder(tmp_path):
    """atomic_output's --force: a PNG folder replaces the folder there, but a video (a file)
    never deletes a folder that happens to have its name; the folder stays as it was."""
    out = tmp_path / "clip.mp4"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(EvgraspError, match="clip.mp4: is a folder"), \
            FrameWriter(out, fps=10, force=True) as writer:
        writer.write(_image(10))
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]  # no temporary left


def test_an_empty_video_is_refused_with_each_commands_message(tmp_path):
    from evgrasp.inference.render import FrameSink

    with pytest.raises(EvgraspError, match="no frames to write"), FrameWriter(tmp_path / "a.mp4", 5):
        pass
    with pytest.raises(EvgraspError, match="no windows to render"), FrameSink(tmp_path / "b.avi", 5):
        pass
    assert list(tmp_path.iterdir()) == []


def test_shared_flags_keep_each_commands_help():
    assert "--force overwrite OUT if it exists --chunk N" in _help("convert")
    assert "--force overwrite OUTPUT if it exists --quiet no progress bar, no summary line" \
        in _help("encode")
    assert "--force overwrite --out / --render outputs" in _help("predict")
    assert "--quiet no progress bar, summary or warnings" in _help("stream")
    assert "--force regenerate every recording, overwriting files --quiet no progress bar or " \
           "summary" in _help("synth")
