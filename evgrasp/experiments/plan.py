"""An experiment as a plan of ordinary ``evgrasp`` commands (seed 004's tables, one per name).

A plan is a list of :class:`Step` s: making the data (``synth``, ``encode``), training
(``fit``, ``fit --stage transfer``) and testing (``test``, once per protocol). Each step is a
real command line with its own output under the experiment folder and the steps it needs, so
the plan can be run here (:mod:`evgrasp.experiments.runner`) or printed for a cluster scheduler
(``evgrasp experiment NAME --print-plan``). Nothing in a step depends on where it runs but the
paths, which are relative to the experiment folder.

Every training run trains on a recording-wise split with a share of each training recording's
frames held out, and is tested twice: on the held-out frames (``image``: the paper's image-wise
protocol, test frames next to training frames) and on the test recordings (``recording``:
recordings the model never saw). Both go in the report side by side.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from evgrasp.errors import EvgraspError

#: the format of plan.json; a folder made with another is refused (``--force`` starts over)
PLAN_FORMAT = "evgrasp-experiment-1"
#: the repository's configs; steps name them ``configs/...`` (so that plan.json does not depend
#: on where the checkout is) and :func:`resolve_arg` makes that a path when a step runs
ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
PROTOCOLS = ("image", "recording")
#: ``--data.test_on`` of each protocol
TEST_ON = {"image": "holdout", "recording": "test"}


@dataclass(frozen=True)
class Scale:
    """Data size and training length of every run of an experiment."""

    name: str
    classes: int             # source (E-Grasp-like) classes
    target_classes: int      # target (Neuro-Grasp-like) classes
    recordings_per_class: int
    seconds: float           # length of each synthetic recording
    input_size: int          # square network input
    epochs: int
    transfer_epochs: int
    batch_size: int
    holdout_fraction: float = 0.1
    grasp_epochs: int = 6     # grasp-nets on the event frames (pixel-wise nets cost more)
    cornell_epochs: int = 30  # grasp-nets on the Cornell folder: a few scenes, more passes


#: smoke: seconds per run, for tests; demo: minutes per run on 2 CPU cores (Table III's 15 runs
#: and 30 tests in about half an hour on a 2-core AMD EPYC: enough frames and epochs for the
#: models to learn the classes, which 12 recordings per class and 6 epochs were not: chance
#: level on new recordings); paper: the paper's 224 x 224 and 100 epochs (seed 004, Table I) on
#: larger synthetic sets
SCALES: dict[str, Scale] = {
    "smoke": Scale("smoke", classes=2, target_classes=2, recordings_per_class=4, seconds=0.2,
                   input_size=32, epochs=1, transfer_epochs=1, batch_size=8,
                   holdout_fraction=0.2, grasp_epochs=1, cornell_epochs=1),
    "demo": Scale("demo", classes=6, target_classes=4, recordings_per_class=48, seconds=0.1,
                  input_size=64, epochs=20, transfer_epochs=10, batch_size=16,
                  grasp_epochs=6, cornell_epochs=15),
    "paper": Scale("paper", classes=10, target_classes=10, recordings_per_class=40, seconds=2.0,
                   input_size=224, epochs=100, transfer_epochs=100, batch_size=16,
                   grasp_epochs=100, cornell_epochs=50),
}


@dataclass(frozen=True)
class Step:
    """One command of a plan.

    ``argv`` are the ``evgrasp`` arguments, paths relative to the experiment folder; ``output``
    is the file whose presence means the step is done (a fit step's ``fit.done``, written by
    the runner once the command succeeded; a test's metrics JSON); ``run`` is the folder of a
    training run (resumed from ``run/checkpoints/last.ckpt`` when that is there); ``row``
    labels a test step's result in the tables (model, setting, protocol, seed, ...)."""

    id: str
    kind: str  # "data", "fit" or "test"
    argv: tuple[str, ...]
    output: str
    needs: tuple[str, ...] = ()
    run: str | None = None
    row: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["argv"], d["needs"] = list(self.argv), list(self.needs)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Step:
        return cls(d["id"], d["kind"], tuple(d["argv"]), d["output"], tuple(d["needs"]),
                   d.get("run"), dict(d.get("row") or {}))


@dataclass(frozen=True)
class Plan:
    """An experiment's steps and the settings that made them (compared on a rerun)."""

    experiment: str
    scale: Scale
    seeds: tuple[int, ...]
    steps: tuple[Step, ...]
    #: grasp-nets' ``--cornell`` folder and ``--cornell-objects`` file (absolute), if given
    cornell: str | None = None
    cornell_objects: str | None = None

    def settings(self) -> dict[str, Any]:
        from evgrasp import __version__

        out = {"format": PLAN_FORMAT, "evgrasp": __version__, "experiment": self.experiment,
               "scale": asdict(self.scale), "seeds": list(self.seeds)}
        if self.cornell:
            out.update(cornell=self.cornell, cornell_objects=self.cornell_objects)
        return out

    def to_json(self) -> dict[str, Any]:
        return {**self.settings(), "steps": [s.to_json() for s in self.steps]}

    def commands(self) -> list[str]:
        """The plan as shell lines, run from the experiment folder, in an order that works."""
        import shlex

        lines = []
        for step in self.steps:
            argv = list(step.argv)
            if step.kind == "fit":
                lines.append(f"mkdir -p {shlex.quote(step.run or '.')}")
            lines.append(" ".join(shlex.quote(resolve_arg(a)) for a in ["evgrasp", *argv]))
            if step.kind == "fit":
                lines.append(f"touch {shlex.quote(step.output)}")
        return lines


def config_arg(path: Path) -> str:
    """``configs/...`` for a file of the repository's configs (see :func:`resolve_arg`)."""
    return path.relative_to(ROOT).as_posix()


def resolve_arg(arg: str) -> str:
    """A step's argument as the command gets it: ``configs/...`` becomes the repository's file."""
    return str(ROOT / arg) if arg.startswith("configs/") else arg


# the data ---------------------------------------------------------------------------------

DATASETS = {"egrasp": ("egrasp", 0), "neuro": ("neuro", 1)}  # name -> (synth domain, seed)


def data_steps(scale: Scale, names: tuple[str, ...] = ("egrasp", "neuro")) -> list[Step]:
    """Synthesise and encode the source (``egrasp``) and target (``neuro``) datasets."""
    steps = []
    for name in names:
        domain, seed = DATASETS[name]
        classes = scale.classes if name == "egrasp" else scale.target_classes
        synth = f"data/{name}"
        steps.append(Step(f"data/{name}/synth", "data", (
            "synth", synth, "--classes", str(classes), "--recordings-per-class",
            str(scale.recordings_per_class), "--seconds", str(scale.seconds), "--seed", str(seed),
            "--domain", domain, "--quiet"), f"{synth}/manifest.json"))
        steps.append(Step(f"data/{name}/encode", "data", ("encode", synth, f"data/{name}.h5"),
                          f"data/{name}.h5", needs=(f"data/{name}/synth",)))
    return steps


def frames_of(dataset: str) -> str:
    return f"data/{dataset}.h5"


# training and testing ---------------------------------------------------------------------

def _logger(run: str) -> str:
    return json.dumps([{"class_path": "pytorch_lightning.loggers.CSVLogger",
                        "init_args": {"save_dir": run, "name": "logs", "version": 0}}])


def scale_overrides(scale: Scale, epochs: int) -> list[str]:
    """The flags every run of ``scale`` gets (after its configs)."""
    size = str(scale.input_size)
    return ["--trainer.max_epochs", str(epochs), "--model.input_size", f"[{size}, {size}]",
            "--data.batch_size", str(scale.batch_size), "--data.num_workers", "0",
            "--data.split", "recording", "--data.holdout_fraction", str(scale.holdout_fraction),
            "--data.cache", "true", "--trainer.enable_progress_bar", "false"]


def train_and_test(run: str, configs: list[str], dataset: str, scale: Scale, seed: int,
                   row: dict[str, Any], *, transfer_from: str | None = None,
                   extra: tuple[str, ...] = (), needs: tuple[str, ...] = ()) -> list[Step]:
    """A fit step (``--stage transfer`` from ``transfer_from``'s best checkpoint when given)
    and a test step per protocol, all in folder ``run``."""
    config_args = [a for c in configs for a in ("--config", c)]
    epochs = scale.transfer_epochs if transfer_from else scale.epochs
    common = [*config_args, "--data.frames", frames_of(dataset), *scale_overrides(scale, epochs),
              "--seed_everything", str(seed), "--data.seed", str(seed), *extra]
    fit_needs = (*needs, f"data/{dataset}/encode")
    fit = ["fit", *common, "--trainer.default_root_dir", run, "--trainer.logger", _logger(run),
           "--checkpoint.dirpath", f"{run}/checkpoints", "--quiet"]
    if transfer_from:
        fit[1:1] = ["--stage", "transfer"]
        fit += ["--transfer.source", f"{transfer_from}/checkpoints/best.ckpt"]
        fit_needs = (*fit_needs, f"{transfer_from}/fit")
    steps = [Step(f"{run}/fit", "fit", tuple(fit), f"{run}/fit.done", fit_needs, run=run,
                  row=dict(row))]
    for protocol in PROTOCOLS:
        test = ["test", *common, "--ckpt_path", f"{run}/checkpoints/best.ckpt",
                "--data.test_on", TEST_ON[protocol], "--metrics_json",
                f"{run}/test_{protocol}.json", "--trainer.logger", "false",
                "--trainer.default_root_dir", run, "--quiet"]
        if transfer_from:
            test[1:1] = ["--stage", "transfer"]
        steps.append(Step(f"{run}/test_{protocol}", "test", tuple(test),
                          f"{run}/test_{protocol}.json", (f"{run}/fit",), run=run,
                          row={**row, "protocol": protocol}))
    return steps


def model_config(model: str) -> list[str]:
    """The config stacked for a registry model: configs/model/NAME.yaml where there is one."""
    path = CONFIGS / "model" / f"{model}.yaml"
    return [config_arg(path)] if path.is_file() else []


def _model_flag(model: str) -> tuple[str, ...]:
    return () if model_config(model) else ("--model.model", model)


SOURCE = config_arg(CONFIGS / "egrasp.yaml")
TRANSFER = config_arg(CONFIGS / "transfer.yaml")

#: Table III's settings: (setting, dataset, transfer)
ABLATION_SETTINGS = (("egrasp", "egrasp", False), ("neuro", "neuro", False),
                     ("neuro_transfer", "neuro", True))
ABLATION_MODELS = ("m1", "m2", "m3", "m4", "m5")
LOSS_WEIGHTS = ("c1", "c2", "c3", "c4", "c5", "c6")
SINGLE_TASK_MODELS = ("csa_aincepnet", "csa_aincepnet_cls", "csa_aincepnet_box")


def _settings_runs(models: tuple[str, ...], scale: Scale, seeds: tuple[int, ...],
                   settings=ABLATION_SETTINGS, loss: str | None = None) -> list[Step]:
    steps: list[Step] = []
    for seed in seeds:
        for model in models:
            extra = _model_flag(model)
            configs = model_config(model) + ([config_arg(CONFIGS / "loss" / f"{loss}.yaml")]
                                             if loss else [])
            tag = f"{model}-{loss}" if loss else model
            source_run = f"runs/{tag}/egrasp/seed{seed}"
            for setting, dataset, transfer in settings:
                run = f"runs/{tag}/{setting}/seed{seed}"
                row = {"model": model, "setting": setting, "seed": seed,
                       **({"loss": loss} if loss else {})}
                base = TRANSFER if transfer else SOURCE
                steps += train_and_test(run, [base, *configs], dataset, scale, seed, row,
                                        transfer_from=source_run if transfer else None,
                                        extra=extra)
    return steps


def ablation(scale: Scale, seeds: tuple[int, ...]) -> list[Step]:
    """Table III: M-1..M-5 on E-Grasp, on Neuro-Grasp from scratch and with transfer."""
    return _settings_runs(ABLATION_MODELS, scale, seeds)


def loss_weights(scale: Scale, seeds: tuple[int, ...]) -> list[Step]:
    """Tables V and VI: C-1..C-6 for every model, on E-Grasp and on Neuro-Grasp after
    transfer (from the E-Grasp run with the same model and weights)."""
    settings = (ABLATION_SETTINGS[0], ABLATION_SETTINGS[2])
    return [s for loss in LOSS_WEIGHTS
            for s in _settings_runs(ABLATION_MODELS, scale, seeds, settings, loss)]


def single_task(scale: Scale, seeds: tuple[int, ...]) -> list[Step]:
    """Table VII: the multi-task model against its single-task halves, in Table III's three
    settings."""
    return _settings_runs(SINGLE_TASK_MODELS, scale, seeds)


#: Tables VIII/IX's rows: the four baselines (evgrasp/models/baselines.py) and CSA-AIncepNet
BASELINE_MODELS = ("convnext", "darknet", "densenet", "vgg16", "m1")


def baselines(scale: Scale, seeds: tuple[int, ...]) -> list[Step]:
    """Tables VIII and IX: ConvNeXt, DarkNet, DenseNet, VGG16 (timm backbones with
    CSA-AIncepNet's heads) and CSA-AIncepNet itself, on E-Grasp (Table VIII) and on
    Neuro-Grasp after transfer from each one's E-Grasp run (Table IX). The runs need timm:
    run the experiment from the environment of ``make setup-baselines``."""
    settings = (ABLATION_SETTINGS[0], ABLATION_SETTINGS[2])
    return _settings_runs(BASELINE_MODELS, scale, seeds, settings)


def repeats(scale: Scale, seeds: tuple[int, ...]) -> list[Step]:
    """Fig. 5: CSA-AIncepNet trained on E-Grasp once per seed (the curves' spread)."""
    return _settings_runs(("m1",), scale, seeds, settings=(ABLATION_SETTINGS[0],))


#: the pixel-wise detectors of ``grasp-nets``: GR-ConvNet and the seed networks 000-003
GRASP_NETS = ("grconvnet", "tdmagnet", "lgarnet2", "odgnet", "aagdn")


def pixel_input_size(model: str, scale: Scale) -> int:
    """The square input of ``model`` at ``scale``: the scale's, rounded up to the model's
    stride; at the paper scale, the model's paper's (GR-ConvNet 224, AAGDN 320, ...)."""
    from evgrasp.models.grasp import default_input_size, model_stride

    if scale.name == "paper":
        return default_input_size(model)[0]
    stride = model_stride(model)
    return -(-scale.input_size // stride) * stride


#: ``model.grasp_pixel_weight`` of every network in ``grasp-nets``: on event frames, where grasp
#: pixels are ~1 % of a frame, the papers' plain mean loss left GR-ConvNet at 0.03 validation
#: accuracy after 6 epochs and 20 gave 0.81 (docs/training.md); the same for every network
EVENT_GRASP_PIXEL_WEIGHT = 20.0


def _pixel_run(run: str, model: str, frames: str, needs: str, size: str, batch_size: int,
               epochs: int, seed: int, options: list[str], row: dict[str, Any],
               ckpt: str, test_name: str) -> list[Step]:
    """The fit and test steps of one grasp-nets run: ``model`` with its own config on
    ``frames`` (made by step ``needs``), ``options`` its split and anything else its arm sets;
    the test uses ``checkpoints/CKPT`` and writes ``TEST_NAME.json``."""
    common = ["--config", config_arg(CONFIGS / "grasp" / f"{model}.yaml"),
              "--data.frames", frames, *options, "--model.input_size", size,
              "--data.batch_size", str(batch_size), "--data.num_workers", "0",
              "--data.cache", "true", "--trainer.max_epochs", str(epochs),
              "--trainer.enable_progress_bar", "false",
              "--model.grasp_pixel_weight", str(EVENT_GRASP_PIXEL_WEIGHT),
              "--seed_everything", str(seed), "--data.seed", str(seed)]
    fit = ["fit", *common, "--trainer.default_root_dir", run, "--trainer.logger", _logger(run),
           "--checkpoint.dirpath", f"{run}/checkpoints", "--quiet"]
    test = ["test", *common, "--ckpt_path", f"{run}/checkpoints/{ckpt}",
            "--metrics_json", f"{run}/{test_name}.json", "--trainer.logger", "false",
            "--trainer.default_root_dir", run, "--quiet"]
    return [Step(f"{run}/fit", "fit", tuple(fit), f"{run}/fit.done", (needs,), run=run, row=row),
            Step(f"{run}/{test_name}", "test", tuple(test), f"{run}/{test_name}.json",
                 (f"{run}/fit",), run=run, row=row)]


def grasp_nets(scale: Scale, seeds: tuple[int, ...], cornell: str | None = None,
               cornell_objects: str | None = None) -> list[Step]:
    """Issue 20's comparison: every seed grasp network and GR-ConvNet, each with its own
    config (configs/grasp/NAME.yaml: the paper's loss, optimiser, labels), trained on the
    synthetic E-Grasp event frames with a recording-wise split (the grasp pixels weighted as
    :data:`EVENT_GRASP_PIXEL_WEIGHT` says, the same for all) and tested on the test recordings
    with the rectangle metric; with ``cornell`` (a Cornell dataset folder) also
    :func:`cornell_runs`."""
    split = ["--data.channels", "[frequency, sae, lif]", "--data.split", "recording",
             "--data.val_fraction", "0.15", "--data.test_fraction", "0.15"]
    steps: list[Step] = []
    for seed in seeds:
        for model in GRASP_NETS:
            row = {"model": model, "setting": "events", "protocol": "recording", "seed": seed}
            steps += _pixel_run(f"runs/{model}/events/seed{seed}", model, frames_of("egrasp"),
                                "data/egrasp/encode", str(pixel_input_size(model, scale)),
                                scale.batch_size, scale.grasp_epochs, seed, split, row,
                                "best.ckpt", "test_recording")
    if cornell:
        steps += cornell_runs(scale, seeds, cornell, cornell_objects)
    return steps


#: the Cornell protocol: 5-fold cross-validation (Jiang et al. 2011; GRASP-NETS.md), scenes
#: cropped to their centred 320 x 320 (the grasped objects sit in the middle of the 640 x 480
#: images) before the letterbox
CORNELL_FOLDS = 5
CORNELL_CROP = 320
#: decoding on short Cornell runs: their Q peaks stay below the default threshold 0.2
CORNELL_DECODE = '{"threshold": 0.05}'


def cornell_runs(scale: Scale, seeds: tuple[int, ...], cornell: str,
                 objects: str | None = None) -> list[Step]:
    """Every grasp network on a Cornell folder (RGB-D): imported once, then 5-fold
    cross-validated image-wise and, given an image -> object mapping (``objects``, the full
    dataset's ``z.txt``), object-wise; each fold tested on its held-out fold with the
    checkpoint of its last epoch (the validation split of a small sample is too few images to
    choose an epoch by)."""
    frames = frames_of("cornell")
    argv = ["import", "cornell", cornell, frames, "--crop", str(CORNELL_CROP), "--quiet"]
    if objects:
        argv += ["--objects", objects]
    steps = [Step("data/cornell/import", "data", tuple(argv), frames)]
    protocols = ("image", "object") if objects else ("image",)
    for seed in seeds:
        for model in GRASP_NETS:
            for protocol in protocols:
                for fold in range(CORNELL_FOLDS):
                    options = ["--data.split", protocol, "--data.folds", str(CORNELL_FOLDS),
                               "--data.fold", str(fold), "--data.val_fraction", "0.1",
                               "--model.decode", CORNELL_DECODE]
                    row = {"model": model, "setting": f"cornell_{protocol}",
                           "protocol": protocol, "fold": fold, "seed": seed}
                    steps += _pixel_run(f"runs/{model}/cornell_{protocol}/seed{seed}/fold{fold}",
                                        model, frames, "data/cornell/import",
                                        str(pixel_input_size(model, scale)),
                                        min(scale.batch_size, 4), scale.cornell_epochs, seed,
                                        options, row, "last.ckpt", f"test_{protocol}")
    return steps


#: experiment name -> (plan builder, data it needs, default number of seeds)
EXPERIMENTS = {
    "ablation": (ablation, ("egrasp", "neuro"), 1),
    "loss-weights": (loss_weights, ("egrasp", "neuro"), 1),
    "single-task": (single_task, ("egrasp", "neuro"), 1),
    "baselines": (baselines, ("egrasp", "neuro"), 1),
    "repeats": (repeats, ("egrasp",), 30),
    "grasp-nets": (grasp_nets, ("egrasp",), 1),
}


def build_plan(experiment: str, scale: str | Scale = "demo", seeds: int | None = None,
               cornell: str | Path | None = None,
               cornell_objects: str | Path | None = None) -> Plan:
    """The plan of ``experiment`` at ``scale`` with ``seeds`` repeats (seeds 0..N-1; default:
    1, and the paper's 30 for ``repeats``); ``grasp-nets`` takes a Cornell dataset folder
    (``cornell``) and its image -> object mapping (``cornell_objects``) for its RGB-D arm."""
    if experiment not in EXPERIMENTS:
        raise EvgraspError(f"unknown experiment {experiment!r} (choose from "
                           f"{', '.join(EXPERIMENTS)})")
    if isinstance(scale, str):
        if scale not in SCALES:
            raise EvgraspError(f"unknown --scale {scale!r} (choose from {', '.join(SCALES)})")
        scale = SCALES[scale]
    builder, datasets, default_seeds = EXPERIMENTS[experiment]
    n = default_seeds if seeds is None else seeds
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise EvgraspError(f"--seeds must be a positive integer, not {seeds!r}")
    seed_list = tuple(range(n))
    extra: dict[str, str | None] = {}
    if cornell is not None or cornell_objects is not None:
        if experiment != "grasp-nets":
            raise EvgraspError("--cornell and --cornell-objects belong to grasp-nets, not "
                               f"{experiment}")
        if cornell is None:
            raise EvgraspError("--cornell-objects needs --cornell (the dataset's folder)")
        folder = Path(cornell).expanduser().resolve()
        if not folder.is_dir():
            raise EvgraspError(f"{cornell}: not a folder (--cornell takes a Cornell grasp "
                               "dataset's folder: pcdNNNNr.png, pcdNNNNd.tiff, pcdNNNNcpos.txt)")
        extra["cornell"] = str(folder)
        if cornell_objects is not None:
            objects = Path(cornell_objects).expanduser().resolve()
            if not objects.is_file():
                raise EvgraspError(f"{cornell_objects}: no such file (--cornell-objects takes "
                                   "an image -> object mapping such as the dataset's z.txt)")
            extra["cornell_objects"] = str(objects)
    steps = data_steps(scale, datasets) + builder(scale, seed_list, **extra)
    return Plan(experiment, scale, seed_list, tuple(steps), **extra)
