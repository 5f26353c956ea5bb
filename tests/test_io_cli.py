"""`evgrasp info` and `evgrasp convert` through the real console script."""

from __future__ import annotations

import json

import pytest
from conftest import assert_clean_error, run_cli

from evgrasp.io import read_events


def test_info_json_of_the_real_recording(davis346_aedat4):
    proc = run_cli("info", davis346_aedat4, "--json", check=True)
    info = json.loads(proc.stdout)
    assert info["format"] == "aedat4" and info["camera"] == "DAVIS346_00000104"
    assert (info["width"], info["height"], info["events"]) == (346, 260, 117_667)
    assert info["t_start_us"] == 1633953690975950 and info["t_end_us"] == 1633953691105949
    assert abs(info["duration_s"] - 0.129999) < 1e-9
    assert round(info["on_fraction"], 3) == 0.615 and info["skipped_non_polarity"] == 0


def test_info_text_and_header_only_file(davis346_header_only):
    proc = run_cli("info", davis346_header_only, check=True)
    assert "aedat2" in proc.stdout and "346 x 260" in proc.stdout and "events      0" in proc.stdout
    info = json.loads(run_cli("info", "--json", davis346_header_only, check=True).stdout)
    assert info["events"] == 0 and info["t_start_us"] is None


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_convert_chain_keeps_every_event(davis346_aedat4, tmp_path):
    src = davis346_aedat4
    for name in ("a.aedat", "b.aedat3", "c.npy", "d.aedat4"):
        proc = run_cli("convert", src, tmp_path / name, "--chunk", "30000", check=True)
        assert "wrote 117,667 events" in proc.stdout
        src = tmp_path / name
    assert read_events(src).equals(read_events(davis346_aedat4))
    assert json.loads(run_cli("info", "--json", src, check=True).stdout)["camera"] == \
        "DAVIS346_00000104"


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_convert_refuses_existing_output_without_force(davis346_aedat4, tmp_path):
    out = tmp_path / "x.aedat3"
    run_cli("convert", davis346_aedat4, out, "--quiet", check=True)
    assert_clean_error(run_cli("convert", davis346_aedat4, out), "already exists")
    run_cli("convert", davis346_aedat4, out, "--force", "--quiet", check=True)


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_cli_bad_input_is_one_line_and_status_2(tmp_path):
    empty = tmp_path / "empty.aedat4"
    empty.write_bytes(b"")
    assert_clean_error(run_cli("info", empty), str(empty), "(byte 0)", "file is empty")
    junk = tmp_path / "junk.aedat"
    junk.write_bytes(b"not an event file\n")
    assert_clean_error(run_cli("info", junk), "no AEDAT magic line")
    assert_clean_error(run_cli("info", tmp_path / "missing.aedat"), "no such file")
    assert_clean_error(run_cli("convert", junk, tmp_path / "o.txt"), "no AEDAT magic line")
    trunc = tmp_path / "t.aedat4"
    trunc.write_bytes(b"#!AER-DAT4.0\r\n\x10\x00")
    assert_clean_error(run_cli("info", trunc), "AEDAT 4.0")
    assert not (tmp_path / "o.txt").exists()


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
@pytest.mark.parametrize("command", ["convert", "encode", "synth"])
def test_an_output_that_cannot_be_created_is_one_line(davis346_aedat4, tmp_path, command):
    """A file where OUTPUT's folder should be, or a folder where nothing can be created:
    one line naming the path, exit 2, no traceback."""
    (tmp_path / "plain").write_text("a file, not a folder")
    blocked = tmp_path / "plain" / "sub"
    args = {"convert": ["convert", davis346_aedat4, blocked / "o.aedat"],
            "encode": ["encode", davis346_aedat4, blocked / "o.h5"],
            "synth": ["synth", blocked / "synth", "--recordings", "1", "--seconds", "0.1"]}
    why = "Not a directory" if command == "synth" else "a file is in the way"
    assert_clean_error(run_cli(*args[command]), str(blocked), why)
    if command != "synth":  # a folder that takes no new files: the OS error, as one line
        args[command][-1] = "/proc/evgrasp_out" + args[command][-1].suffix
        assert_clean_error(run_cli(*args[command]), "/proc/")


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_truncated_tail_is_a_warning_not_an_error(davis346_aedat4, tmp_path):
    out = tmp_path / "t.aedat"
    run_cli("convert", davis346_aedat4, out, "--quiet", check=True)
    out.write_bytes(out.read_bytes()[:-3])
    proc = run_cli("info", "--json", out, check=True)
    assert json.loads(proc.stdout)["events"] == 117_666
    assert proc.stderr.startswith("evgrasp: warning:") and "dropped 5 bytes" in proc.stderr
    assert run_cli("info", "--quiet", out, check=True).stderr == ""


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_cli_start_up_hides_scipy_from_numba_only_while_numba_loads():
    """The command imports Numba without its SciPy checks (start-up time), yet SciPy imports
    normally afterwards and our kernels compile without Numba's BLAS support."""
    import subprocess
    import sys

    code = """
import sys
from evgrasp.cli import _numba_without_scipy
_numba_without_scipy()
assert "numba" in sys.modules and "scipy.linalg" not in sys.modules
import numpy as np
from evgrasp.encode import EncoderConfig, encode_events
from evgrasp.events import Events
ev = Events(np.arange(0, 50_000, 10), np.full(5000, 3), np.full(5000, 4), np.ones(5000), (8, 6))
frames, _, _ = encode_events(ev, EncoderConfig())
assert frames.shape[1:] == (3, 6, 8) and frames[0, 0, 4, 3] > 0
import scipy.linalg
assert abs(scipy.linalg.det(np.eye(3)) - 1.0) < 1e-12
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_cli_start_up_loads_numba_without_collecting_then_freezes_it():
    """A fresh command process loads Numba with the collector off, freezes the loaded objects
    and turns the collector back on; where Numba is already loaded nothing changes."""
    import subprocess
    import sys

    code = """
import gc, sys
from evgrasp.cli import _start_up
before = gc.get_stats()[0]["collections"]
_start_up()
assert "numba" in sys.modules and gc.isenabled()
assert gc.get_stats()[0]["collections"] == before, "collected while Numba loaded"
frozen = gc.get_freeze_count()
assert frozen > 100_000, frozen
_start_up()  # Numba loaded: no second freeze
assert gc.get_freeze_count() == frozen and gc.isenabled()
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("preset", [None, "2"])
def test_cli_start_up_starts_numpy_with_one_openblas_thread_unless_set(preset):
    """``import evgrasp.cli`` does not import NumPy, so the command can default OpenBLAS to one
    thread (no idle worker spinning on the other core); a value the user set is kept."""
    import os
    import subprocess
    import sys

    code = """
import os, sys
import evgrasp.cli
assert "numpy" not in sys.modules, "evgrasp.cli imported NumPy"
evgrasp.cli._openblas_single_thread()
import numpy
print(os.environ["OPENBLAS_NUM_THREADS"], len(os.listdir("/proc/self/task")))
"""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if preset:
        env["OPENBLAS_NUM_THREADS"] = preset
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    value, threads = proc.stdout.split()
    assert value == (preset or "1")
    if not preset:
        assert threads == "1"  # the interpreter's own thread only: no OpenBLAS workers
