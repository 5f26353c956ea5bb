"""Test tiers: ``make test-fast`` runs the suite less exactly the tests marked ``slow``.

The pytest lines are read from the Makefile's ``test`` and ``test-fast`` recipes. Run by
``make test-fast`` itself, the check reads this session: what it collected, what ``-m`` kept and
what it deselected (conftest records that), and which carry the ``slow`` marker. Run any other
way (``make test``, one file), it collects the fast line as written in the Makefile in a
subprocess with a small plugin that records the same (importing every test module takes some
15 s of CPU, so the fast tier does not pay for it). Either way one collection gives both tiers
and the whole suite that ``make test`` runs.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import textwrap

import pytest
from conftest import DESELECTED, ROOT

PLUGIN = textwrap.dedent("""
    import json, os

    _deselected = []

    def pytest_deselected(items):
        _deselected.extend(items)

    def pytest_collection_finish(session):
        def row(item, kept):
            return {"id": item.nodeid, "kept": kept,
                    "slow": item.get_closest_marker("slow") is not None}
        rows = [row(i, True) for i in session.items] + [row(i, False) for i in _deselected]
        with open(os.environ["EVGRASP_TIERS_OUT"], "w") as f:
            json.dump(rows, f)
""")


def recipe(target: str) -> list[str]:
    """The command lines of a Makefile target's recipe (tab-indented lines after ``target:``)."""
    lines = (ROOT / "Makefile").read_text().splitlines()
    starts = [i for i, line in enumerate(lines) if re.match(rf"{re.escape(target)}\s*:", line)]
    assert len(starts) == 1, f"Makefile has {len(starts)} rules for {target}"
    out = []
    for line in lines[starts[0] + 1:]:
        if not line.startswith("\t"):
            break
        out.append(line.strip())
    return out


def pytest_args(target: str, venv: str = "$(VENV)") -> list[str]:
    """Arguments of the one ``VENV/bin/pytest`` command of ``target``'s recipe."""
    runs = [shlex.split(line) for line in recipe(target)
            if line.split(" ")[0] == f"{venv}/bin/pytest"]
    assert len(runs) == 1, recipe(target)
    return runs[0][1:]


def test_the_makefile_tiers():
    assert recipe("test-fast")[0] == recipe("test")[0] == "$(VENV)/bin/ruff check ."
    assert pytest_args("test") == ["-q"]  # `make test` is the whole suite, no selection
    # ... and the baselines' file again where timm imports (in .venv its tests skip)
    assert pytest_args("test", "$(BASELINES_VENV)") == ["-q", "tests/test_baselines.py"]
    assert re.search(r"^test:\s*setup\s+setup-baselines\s*$", (ROOT / "Makefile").read_text(),
                     re.M)
    pytests = [line.split(" ")[0] for line in recipe("test") if line.split(" ")[0].endswith("/pytest")]
    assert pytests == ["$(VENV)/bin/pytest", "$(BASELINES_VENV)/bin/pytest"]
    assert pytest_args("test-fast") == ["-q", "-m", "not slow"]
    assert '$(VENV)/bin/pytest -q -m "not slow"' in recipe("test-fast")
    assert re.search(r"^test-fast:\s*setup\s*$", (ROOT / "Makefile").read_text(), re.M)


def is_make_test_fast(config: pytest.Config) -> bool:
    """Whether this session is ``make test-fast``'s: the testpaths, ``-m "not slow"``, nothing
    else selecting or leaving out tests."""
    return (config.args_source == pytest.Config.ArgsSource.TESTPATHS
            and config.getoption("markexpr") == "not slow"
            and not config.getoption("keyword") and not config.getoption("deselect")
            and not config.getoption("lf", False) and not config.getoption("stepwise", False))


def rows_of_this_session(session: pytest.Session) -> list[dict]:
    def row(item: pytest.Item, kept: bool) -> dict:
        return {"id": item.nodeid, "kept": kept, "slow": item.get_closest_marker("slow") is not None}

    return ([row(i, True) for i in session.items]
            + [row(i, False) for i in session.config.stash.get(DESELECTED, [])])


def rows_of_make_test_fast(tmp_path) -> list[dict]:
    """Collect with the Makefile's fast pytest line in a subprocess (see the module's doc)."""
    (tmp_path / "evgrasp_tiers_plugin.py").write_text(PLUGIN)
    out = tmp_path / "items.json"
    env = {**os.environ, "EVGRASP_TIERS_OUT": str(out),
           "PYTHONPATH": os.pathsep.join(filter(None, [str(tmp_path),
                                                       os.environ.get("PYTHONPATH")]))}
    cmd = [sys.executable, "-m", "pytest", *pytest_args("test-fast"), "--collect-only",
           "-p", "evgrasp_tiers_plugin", "-p", "no:randomly", "-p", "no:cacheprovider"]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    rows = json.loads(out.read_text())
    kept = sum(r["kept"] for r in rows)
    assert proc.stdout.splitlines()[-1].startswith(f"{kept}/{len(rows)} tests collected")
    return rows


def test_make_test_fast_runs_the_suite_without_exactly_the_slow_tests(request, tmp_path):
    if is_make_test_fast(request.config):
        assert pytest_args("test-fast") == ["-q", "-m", "not slow"]
        rows = rows_of_this_session(request.session)
    else:
        rows = rows_of_make_test_fast(tmp_path)
    ids = [r["id"] for r in rows]
    assert len(set(ids)) == len(ids) > 500  # the whole suite, each test once
    fast = {r["id"] for r in rows if r["kept"]}
    slow = {r["id"] for r in rows if r["slow"]}
    assert fast and slow
    assert fast == set(ids) - slow  # kept: exactly the tests without the mark
    # the slow tier holds what trains a model for real
    for needle in ("tests/test_train.py::", "tests/test_transfer.py::",
                   "tests/test_stream.py::test_real_time_replay",
                   "tests/test_infer_predict.py::test_cli_predict"):
        assert any(i.startswith(needle) for i in slow) and not any(i.startswith(needle) for i in fast)
    assert f"tests/test_tiers.py::{request.node.name}" in fast
