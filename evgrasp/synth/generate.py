"""Synthetic recordings and whole datasets: AEDAT 4.0 + labels CSV + classes.txt + manifest.

Every recording is a pure function of the options and its place in the plan (class, index), so
the files are the same whatever the number of worker processes, and an interrupted run can be
resumed: the manifest, rewritten after each finished recording, lists what is complete.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from evgrasp import __version__
from evgrasp.errors import EvgraspError, FormatError
from evgrasp.events import Events
from evgrasp.synth.dvs import DvsParams, DvsSimulator
from evgrasp.synth.look import Look, draw_look
from evgrasp.synth.objects import DOMAINS, ObjectClass, make_class
from evgrasp.synth.scene import SENSOR_SIZE, Scene, make_trajectory, project
from evgrasp.utils import atomic_output
from evgrasp.utils import progress as progress_bar

#: bump when the same options would give different files (2: per-recording looks, the
#: class seed, the generator's name and version in each AEDAT 4.0 file)
SYNTH_VERSION = 2
CAMERA = "DAVIS346_SYNTH"
#: the writing program each AEDAT 4.0 file names (its ``originalModuleName``)
GENERATOR = f"evgrasp.synth {SYNTH_VERSION}"
LIGHTS = ("bright", "dim", "mixed")
MAX_CLASSES = 200
FRAME_US = 1000          # rendering step; labels are written at every frame (1 kHz)
CHUNK_FRAMES = 100       # frames per yielded chunk of events
_DOMAIN_KEY = {"egrasp": 11, "neuro": 22}


@dataclass(frozen=True)
class SynthOptions:
    """What a dataset is made of; ``seed`` and these options fix every byte of it.

    ``seed`` draws the recordings (trajectories, looks, sensor noise); ``class_seed`` (default:
    ``seed``) draws the object classes, so new recordings of the same classes are
    ``class_seed=S, seed=other``.
    """

    classes: int = 10
    recordings_per_class: int = 4
    seconds: float = 2.0
    seed: int = 0
    light: str = "bright"
    domain: str = "egrasp"
    class_seed: int | None = None

    @property
    def classes_seed(self) -> int:
        """The seed the classes are drawn from."""
        return self.seed if self.class_seed is None else self.class_seed

    def check(self) -> None:
        """Raise :class:`EvgraspError` for options out of range."""
        if not 1 <= self.classes <= MAX_CLASSES:
            raise EvgraspError(f"--classes must be 1..{MAX_CLASSES}, got {self.classes}")
        if self.recordings_per_class < 1:
            raise EvgraspError(f"--recordings-per-class must be >= 1, got "
                               f"{self.recordings_per_class}")
        if not (math.isfinite(self.seconds) and 0.01 <= self.seconds <= 3600):
            raise EvgraspError(f"--seconds must be between 0.01 and 3600, got {self.seconds}")
        if self.light not in LIGHTS:
            raise EvgraspError(f"--light must be one of {', '.join(LIGHTS)}, got {self.light!r}")
        if self.domain not in DOMAINS:
            raise EvgraspError(f"--domain must be one of {', '.join(DOMAINS)}, "
                               f"got {self.domain!r}")
        if self.seed < 0:
            raise EvgraspError(f"--seed must be >= 0, got {self.seed}")
        if self.class_seed is not None and self.class_seed < 0:
            raise EvgraspError(f"--class-seed must be >= 0, got {self.class_seed}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class RecordingSpec:
    """One recording of the plan: file stem, class and light."""

    name: str
    class_id: int
    class_name: str
    index: int
    light: str


def plan(opts: SynthOptions) -> list[RecordingSpec]:
    """All recordings of a dataset, class by class; ``mixed`` light alternates bright/dim."""
    out = []
    for c in range(opts.classes):
        name = make_class(c, opts.classes_seed, opts.domain).name
        for j in range(opts.recordings_per_class):
            light = opts.light if opts.light != "mixed" else ("bright", "dim")[j % 2]
            out.append(RecordingSpec(f"{name}_rec{j:03d}", c, name, j, light))
    return out


def dvs_params(domain: str, light: str, rng: np.random.Generator) -> DvsParams:
    """Sensor settings of one recording, drawn per recording: contrast thresholds and their
    pixel-to-pixel spread, refractory period, background activity and hot pixels (more of
    both in dim light, where the photoreceptor is also slower)."""
    dim = light == "dim"
    if domain == "egrasp":
        th = rng.uniform(0.18, 0.3)
        off = th * rng.uniform(0.85, 1.15)
        refractory, hot = rng.uniform(100, 400), int(rng.integers(1, 6 if dim else 4))
        ba = rng.uniform(0.05, 0.5) * (5.0 if dim else 1.0)
        hot_hz = 150.0
    else:
        th = rng.uniform(0.22, 0.36)
        off = th * rng.uniform(0.85, 1.15)
        refractory, hot = rng.uniform(200, 500), int(rng.integers(25, 46) if dim
                                                     else rng.integers(18, 36))
        ba = rng.uniform(0.2, 1.2) * (3.0 if dim else 1.0)
        hot_hz = 300.0
    return DvsParams(threshold_on=th, threshold_off=off,
                     threshold_spread=float(rng.uniform(0.02, 0.05)),
                     refractory_us=float(refractory),
                     lowpass_tau_us=float(rng.uniform(2000, 5000)) if dim else 0.0,
                     background_hz=float(ba), hot_pixels=hot, hot_pixel_hz=hot_hz)


class SynthRecording:
    """One synthetic recording: its events (streamed in time order) and its grasp labels."""

    def __init__(self, opts: SynthOptions, spec: RecordingSpec, obj: ObjectClass | None = None):
        self.opts, self.spec = opts, spec
        self.obj = obj or make_class(spec.class_id, opts.classes_seed, opts.domain)
        self.sensor_size = SENSOR_SIZE
        self.camera = CAMERA
        self.duration_us = int(round(opts.seconds * 1e6))
        ss = np.random.SeedSequence([opts.seed, _DOMAIN_KEY[opts.domain], spec.class_id,
                                     spec.index])
        self._seeds = ss.spawn(4)  # trajectory, scene textures, sensor, look
        self.look: Look = draw_look(np.random.default_rng(self._seeds[3]), opts.domain,
                                    spec.light)
        self.trajectory = make_trajectory(np.random.default_rng(self._seeds[0]), self.obj,
                                          opts.domain, self.sensor_size, self.look)
        n = -(-self.duration_us // FRAME_US)
        self.frame_times_us = np.minimum(np.arange(n + 1, dtype=np.int64) * FRAME_US,
                                         self.duration_us)

    def labels(self) -> tuple[np.ndarray, list[str], np.ndarray]:
        """Label rows at 1 kHz: ``t_us`` (M,), class names, corners (M, 4, 2) in sensor pixels."""
        h = self.trajectory.homographies(self.frame_times_us * 1e-6)
        g = len(self.obj.grasps)
        corners = project(h, self.obj.grasps.reshape(-1, 2)).reshape(-1, 4, 2)
        w, hgt = self.sensor_size
        corners[..., 0] = corners[..., 0].clip(0, w)
        corners[..., 1] = corners[..., 1].clip(0, hgt)
        t = np.repeat(self.frame_times_us, g)
        return t, [self.spec.class_name] * len(t), corners

    def chunks(self) -> Iterator[Events]:
        """The events in time order, one chunk per ``CHUNK_FRAMES`` frames."""
        scene = Scene(self.obj, self.trajectory, np.random.default_rng(self._seeds[1]),
                      self.look, self.sensor_size)
        rng = np.random.default_rng(self._seeds[2])
        params = dvs_params(self.opts.domain, self.spec.light, rng)
        h = self.trajectory.homographies(self.frame_times_us * 1e-6)
        buffers = [scene.render(h[0]), np.empty_like(scene.render(h[0]))]
        sim = DvsSimulator(params, buffers[0], float(self.frame_times_us[0]), rng, self.camera)
        n = len(self.frame_times_us) - 1
        for k in range(1, n + 1):
            frame = scene.render(h[k], out=buffers[k % 2])  # the simulator keeps the other
            sim.step(frame, float(self.frame_times_us[k]))
            if k % CHUNK_FRAMES == 0 or k == n:
                events = sim.take()
                if len(events):
                    yield events

    def events(self) -> Events:
        """All events at once (small recordings, tests)."""
        parts = list(self.chunks())
        return Events.concat(parts) if parts else Events.empty(self.sensor_size, self.camera)


def write_one(out_dir: str | Path, opts: SynthOptions, spec: RecordingSpec) -> dict:
    """Write ``NAME.aedat4`` and ``NAME.csv`` of one recording; its manifest entry."""
    from evgrasp.io import write_recording
    from evgrasp.labels import write_labels_csv

    out_dir = Path(out_dir)
    rec = SynthRecording(opts, spec)
    events_path, labels_path = out_dir / f"{spec.name}.aedat4", out_dir / f"{spec.name}.csv"
    count = write_recording(events_path, rec.chunks(), rec.sensor_size, rec.camera, force=True,
                            module=GENERATOR)
    with atomic_output(labels_path, force=True) as tmp:
        write_labels_csv(tmp, *rec.labels())
    return {"name": spec.name, "events_file": events_path.name, "labels_file": labels_path.name,
            "class": spec.class_name, "class_id": spec.class_id, "light": spec.light,
            "look": {"illumination": round(rec.look.illumination, 4),
                     "speed": round(rec.look.speed, 3),
                     "tilt_deg": round(float(np.degrees(rec.look.tilt)), 2),
                     "table": rec.look.table, "distractors": rec.look.distractors},
            "seconds": opts.seconds, "events": int(count),
            "events_per_second": round(count / opts.seconds, 1),
            "grasps": len(rec.obj.grasps)}


def _write_one_args(args: tuple) -> dict:
    import cv2

    cv2.setNumThreads(1)  # one core per worker process
    return write_one(*args)


def _manifest(opts: SynthOptions, classes: list[str], entries: dict[str, dict],
              order: list[str], complete: bool) -> dict:
    return {"generator": "evgrasp.synth", "generator_version": SYNTH_VERSION,
            "class_seed": opts.classes_seed,
            "evgrasp_version": __version__, "seed": opts.seed, "options": opts.to_dict(),
            "sensor_size": list(SENSOR_SIZE), "camera": CAMERA, "label_rate_hz": 1e6 / FRAME_US,
            "classes": classes, "complete": complete,
            "recordings": [entries[n] for n in order if n in entries]}


def _write_json(path: Path, data: dict) -> None:
    with atomic_output(path, force=True) as tmp:
        tmp.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")


def _resumable(out_dir: Path, opts: SynthOptions, force: bool) -> dict[str, dict]:
    """Entries of recordings already complete in ``out_dir`` (empty with ``force``)."""
    path = out_dir / "manifest.json"
    if force or not path.exists():
        return {}
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
        old_opts, old_version = old["options"], old["generator_version"]
        entries = {r["name"]: r for r in old["recordings"]}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise FormatError(path, f"not a synth manifest ({exc}); use --force to regenerate"
                          ) from None
    if old_opts != opts.to_dict() or old_version != SYNTH_VERSION:
        raise EvgraspError(f"{out_dir}: holds a dataset made with other options or generator "
                           "version; use --force to regenerate it or choose another directory")
    return {n: e for n, e in entries.items()
            if (out_dir / e["events_file"]).is_file() and (out_dir / e["labels_file"]).is_file()}


def generate_dataset(out_dir: str | Path, opts: SynthOptions, jobs: int = 1,
                     force: bool = False, progress: bool = False) -> dict:
    """Write a whole dataset into ``out_dir``; returns the manifest.

    A rerun with the same options skips recordings already complete; ``force`` regenerates
    everything. ``jobs`` worker processes share the recordings; the files do not depend on it.
    """
    opts.check()
    if jobs < 1:
        raise EvgraspError(f"--jobs must be >= 1, got {jobs}")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise EvgraspError(f"{out_dir}: exists and is not a directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    done = _resumable(out_dir, opts, force)
    specs = plan(opts)
    classes = list(dict.fromkeys(s.class_name for s in specs))
    order = [s.name for s in specs]
    manifest_exists = (out_dir / "manifest.json").exists()
    if not manifest_exists and not force:
        for s in specs:  # files of an unknown origin are not overwritten silently
            if (out_dir / f"{s.name}.aedat4").exists() or (out_dir / f"{s.name}.csv").exists():
                raise EvgraspError(f"{out_dir / s.name}.aedat4: already exists and no "
                                   "manifest.json says how it was made (use --force)")
    with atomic_output(out_dir / "classes.txt", force=True) as tmp:
        tmp.write_text("".join(f"{c}\n" for c in classes), encoding="utf-8")
    entries = dict(done)
    _write_json(out_dir / "manifest.json", _manifest(opts, classes, entries, order, False))
    todo = [s for s in specs if s.name not in done]
    bar = progress_bar(len(specs), initial=len(specs) - len(todo), unit="rec", desc="synth",
                       enabled=progress)
    try:
        if jobs == 1 or len(todo) <= 1:
            for s in todo:
                entries[s.name] = write_one(out_dir, opts, s)
                _write_json(out_dir / "manifest.json",
                            _manifest(opts, classes, entries, order, False))
                bar.update()
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
                futures = [pool.submit(_write_one_args, (out_dir, opts, s)) for s in todo]
                for fut in as_completed(futures):
                    entry = fut.result()
                    entries[entry["name"]] = entry
                    _write_json(out_dir / "manifest.json",
                                _manifest(opts, classes, entries, order, False))
                    bar.update()
    finally:
        bar.close()
    manifest = _manifest(opts, classes, entries, order, True)
    _write_json(out_dir / "manifest.json", manifest)
    return manifest
