"""Run a :class:`~evgrasp.experiments.plan.Plan` in an experiment folder: resumable, in parallel.

The folder holds ``plan.json`` (what the steps are and the settings that made them), one folder
per training run and the data. A step is done when its output is there; a fit step that was
interrupted resumes from its ``last.ckpt``; ``jobs`` steps run at once as separate processes
(each an ordinary ``evgrasp`` command, its output in ``<run>/<step>.log``), sharing the cores
out among them. A step that fails
stops the experiment: the steps already running finish, the finished ones are kept, and the
error names the step and its log. A folder made by another plan (another version, scale, seeds
or experiment) is refused: results are never mixed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path

from evgrasp.errors import EvgraspError
from evgrasp.experiments.plan import Plan, Step, resolve_arg
from evgrasp.utils import atomic_output, usable_cores

EVGRASP = str(Path(sys.executable).with_name("evgrasp"))


def prepare_folder(plan: Plan, folder: Path, force: bool = False) -> Path:
    """Create ``folder`` with ``plan.json``, or check that the one there is this plan's.

    With ``force`` a folder of another plan is moved aside (``NAME.replaced-TIME``, with a
    note), never deleted."""
    folder = Path(folder)
    path = folder / "plan.json"
    wanted = plan.to_json()
    if path.is_file():
        try:
            there = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise EvgraspError(f"{path}: not a readable plan ({exc})") from None
        if there == wanted:
            return path
        keys = [*wanted, *(k for k in there if k not in wanted)]  # settings of either plan
        what = [k for k in keys if k != "steps" and there.get(k) != wanted.get(k)] or ["steps"]
        if not force:
            raise EvgraspError(f"{folder}: made by another plan (its {', '.join(what)} "
                               "differ); use --force to move it aside and start over, or "
                               "another --out")
        aside = folder.with_name(f"{folder.name}.replaced-{datetime.now():%Y%m%d-%H%M%S}")
        folder.rename(aside)
        print(f"evgrasp: moved the earlier {folder} aside to {aside}", file=sys.stderr)
    elif folder.exists() and any(folder.iterdir()):
        raise EvgraspError(f"{folder}: exists and holds no plan.json (not an experiment "
                           "folder); choose another --out")
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, force=True) as tmp:
        tmp.write_text(json.dumps(wanted, indent=1) + "\n")
    return path


def is_done(step: Step, folder: Path) -> bool:
    return (folder / step.output).is_file()


def step_argv(step: Step, folder: Path) -> list[str]:
    """The command line of ``step``; a fit resumes from its run's ``last.ckpt`` if there."""
    argv = [EVGRASP, *map(resolve_arg, step.argv)]
    if step.kind == "fit" and step.run and (folder / step.run / "checkpoints" / "last.ckpt").is_file():
        argv += ["--ckpt_path", f"{step.run}/checkpoints/last.ckpt"]
    return argv


def log_path(step: Step, folder: Path) -> Path:
    return folder / f"{step.id}.log"


def run_plan(plan: Plan, folder: Path, jobs: int = 1,
             say: Callable[[str], None] | None = None) -> dict[str, float]:
    """Run the steps of ``plan`` not done yet in ``folder`` (see :func:`prepare_folder`),
    ``jobs`` at a time; the seconds each step took."""
    folder = Path(folder)
    say = say or (lambda line: print(line, file=sys.stderr, flush=True))
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise EvgraspError(f"--jobs must be a positive integer, not {jobs!r}")
    steps = {s.id: s for s in plan.steps}
    done = {s.id for s in plan.steps if is_done(s, folder)}
    todo = [s for s in plan.steps if s.id not in done]
    say(f"experiment {plan.experiment} ({plan.scale.name}): {len(done)} of {len(steps)} steps "
        f"done, {len(todo)} to run, {jobs} at a time, in {folder}")
    env = job_environment(jobs)
    running: dict[str, tuple[subprocess.Popen, float, Path]] = {}
    seconds: dict[str, float] = {}
    failed: tuple[Step, int] | None = None
    try:
        while todo or running:
            ready = [s for s in todo if all(n in done for n in s.needs)] if failed is None else []
            while ready and len(running) < jobs:
                step = ready.pop(0)
                todo.remove(step)
                log = log_path(step, folder)
                log.parent.mkdir(parents=True, exist_ok=True)
                if step.run:
                    (folder / step.run).mkdir(parents=True, exist_ok=True)
                argv = step_argv(step, folder)
                with open(log, "a") as fh:
                    fh.write(f"$ {' '.join(argv)}\n")
                    fh.flush()
                    proc = subprocess.Popen(argv, cwd=folder, stdout=fh, env=env,
                                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
                running[step.id] = (proc, time.monotonic(), log)
                say(f"  start {step.id}")
            if not running:
                if failed is None and todo:  # nothing can start: a need is missing from the plan
                    raise EvgraspError(f"plan: {todo[0].id} needs steps that never run")
                break
            time.sleep(0.2)
            for sid, (proc, t0, _log) in list(running.items()):
                status = proc.poll()
                if status is None:
                    continue
                del running[sid]
                step = steps[sid]
                seconds[sid] = time.monotonic() - t0
                if status != 0:
                    failed = failed or (step, status)
                    continue
                if step.kind == "fit":
                    with atomic_output(folder / step.output, force=True) as tmp:
                        tmp.write_text(f"{seconds[sid]:.1f} s\n")
                if not is_done(step, folder):
                    failed = failed or (step, 0)
                    continue
                done.add(sid)
                say(f"  done  {sid} ({seconds[sid]:.0f} s)")
    finally:
        for proc, _, _ in running.values():  # a stop of the experiment stops its runs
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)  # Lightning saves what resumes the run
        for proc, _, _ in running.values():
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
    if failed is not None:
        step, status = failed
        why = f"exit status {status}" if status else f"no {step.output} written"
        raise EvgraspError(f"step {step.id} failed ({why}); see {log_path(step, folder)} "
                           "(finished steps are kept: run the experiment again to go on)")
    return seconds


#: the thread-pool sizes a child process reads at start-up (PyTorch/OpenMP, MKL, Numba)
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def job_environment(jobs: int, cores: int | None = None,
                    environ: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a step when ``jobs`` run at once: the cores shared out among them.

    Every PyTorch process sizes its thread pool to all cores, so two runs side by side on two
    cores would each run two threads and thrash; each job gets ``cores // jobs`` threads (at
    least one). Thread counts the user set are kept."""
    env = dict(os.environ if environ is None else environ)
    if jobs > 1:
        threads = str(max(1, (cores or usable_cores()) // jobs))
        for name in THREAD_VARIABLES:
            env.setdefault(name, threads)
    return env
