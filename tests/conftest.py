"""Shared fixtures: the real recordings of ../shared/data and a runner for the real CLI."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("EVGRASP_SHARED_DATA", ROOT.parent / "shared" / "data"))
EVGRASP = Path(sys.executable).with_name("evgrasp")


def shared_file(name: str) -> Path:
    """Path of a real recording in ../shared/data; skips the test when it is absent."""
    path = SHARED_DATA / name
    if not path.is_file():
        pytest.skip(f"real recording {name} not found in {SHARED_DATA}")
    return path


@pytest.fixture
def davis346_aedat4() -> Path:
    return shared_file("davis346_aestream.aedat4")


@pytest.fixture
def dvxplorer_aedat4() -> Path:
    return shared_file("dvxplorer_tonic.aedat4")


@pytest.fixture
def davis346_header_only() -> Path:
    return shared_file("davis346_header_only_tonic.aedat")


def run_cli(*args: str | os.PathLike, check: bool = False, timeout: float = 600,
            cwd: str | os.PathLike | None = None) -> subprocess.CompletedProcess:
    """Run the installed ``evgrasp`` console script (the real entry point)."""
    cmd = [str(EVGRASP), *map(str, args)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          stdin=subprocess.DEVNULL)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def assert_clean_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    """A bad input: exit 2, one line on stderr naming the problem, no traceback."""
    err = proc.stderr.strip()
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(err.splitlines()) == 1, err
    for needle in needles:
        assert needle in err, (needle, err)


def read_or_refuse(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` and read every event in chunks of 64: the reader either
    finishes (recovery warnings allowed) or refuses with our own error, nothing else."""
    import warnings

    from evgrasp.errors import EvgraspError
    from evgrasp.io import RecoveryWarning, open_recording

    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecoveryWarning)
        try:
            sum(len(c) for c in open_recording(path).chunks(max_events=64))
        except EvgraspError:
            pass
