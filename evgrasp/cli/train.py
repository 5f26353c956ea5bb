"""``evgrasp fit|validate|test``: LightningCLI over GraspModule and GraspDataModule.

``run_lightning(argv)`` picks the CLI class of the ``--stage`` (default ``source``: train on one
dataset; a later stage, e.g. ``transfer``, registers its own subclass in :data:`STAGES`), runs
it, and turns every parse error or bad input into one :class:`EvgraspError` line (exit 2).
"""

from __future__ import annotations

import inspect
import json
import logging
import math
import pydoc
import sys
import types
import typing
import warnings
from argparse import ArgumentError
from pathlib import Path
from typing import Any

from evgrasp.errors import EvgraspError, FormatError
from evgrasp.utils import atomic_output, stderr_is_terminal

SUBCOMMANDS = ("fit", "validate", "test")
#: hyperparameters that define the network: taken from the checkpoint when --ckpt_path is given
CKPT_MODEL_KEYS = ("model", "input_size", "lambda_cls", "lambda_box", "lr", "channels_last",
                   "jaccard_thresholds")
#: values the data module knows from the frames file and hands to the module
DATA_TO_MODEL = ("num_classes", "class_names", "in_channels", "sensor_size", "encoder")
#: the same for the pixel-wise stage
PIXEL_DATA_TO_MODEL = ("in_channels", "channels", "sensor_size", "encoder", "max_width_px",
                       "q_fill")
#: pixel-wise hyperparameters that define the network and its decoding (from --ckpt_path)
PIXEL_CKPT_MODEL_KEYS = ("model", "model_options", "input_size", "loss", "loss_weights",
                         "aux_weight", "grasp_pixel_weight", "lr", "decode", "iou_thresholds",
                         "angle_thresholds_deg", "channels_last")
#: ``checkpoint["evgrasp_task"]`` of a pixel-wise checkpoint (evgrasp.training.pixel_module.TASK)
PIXEL_TASK = "pixel-grasp"


def read_checkpoint_hparams(path: str | Path) -> dict[str, Any]:
    """The hyperparameters stored in a GraspModule checkpoint (FormatError if it is not one)."""
    from evgrasp.checkpoint_io import load_weights_only

    ckpt = load_weights_only(path)
    hp = ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None
    if isinstance(ckpt, dict) and ckpt.get("evgrasp_task") == PIXEL_TASK:
        raise FormatError(path, "a pixel-wise grasp detector's checkpoint, not a classifier's "
                                "(train and test it with --stage pixel, e.g. the configs in "
                                "configs/grasp/)")
    if not isinstance(hp, dict) or "class_names" not in hp or "model" not in hp:
        raise FormatError(path, "not an evgrasp GraspModule checkpoint (no hyperparameters)")
    return hp


def one_line(text: str) -> str:
    """Collapse a (possibly multi-line) parser message into a single line."""
    return " ".join(str(text).split())


def share_logger_version(trainer_cfg: Any) -> None:
    """Give the CSV and TensorBoard loggers of one run the same ``version_N``.

    Each would pick the next free ``version_N`` itself, and the first creates its folder on the
    way, so the second would land one higher. Here the next number free in all their folders is
    written into their configs (where none was given) before they are built."""
    loggers = trainer_cfg.get("logger") if trainer_cfg is not None else None
    if not isinstance(loggers, list) or len(loggers) < 2:
        return
    from pytorch_lightning.loggers import CSVLogger, TensorBoardLogger

    def versioned(lg: Any) -> bool:
        cls = pydoc.locate(str(getattr(lg, "class_path", "")))
        return isinstance(cls, type) and issubclass(cls, (CSVLogger, TensorBoardLogger))

    todo = [lg for lg in loggers if versioned(lg) and lg.init_args.get("version") is None]
    if len(todo) < 2:
        return
    taken = [-1]
    for lg in todo:
        root = Path(lg.init_args.get("save_dir") or ".") / str(lg.init_args.get("name") or "")
        if root.is_dir():
            taken += [int(d.name[8:]) for d in root.iterdir()
                      if d.is_dir() and d.name.startswith("version_") and d.name[8:].isdigit()]
    for lg in todo:
        lg.init_args["version"] = max(taken) + 1


def _build_cli_class():
    # pytorch_lightning is imported here so that `evgrasp --help` stays fast
    from pytorch_lightning.callbacks import ModelCheckpoint
    from pytorch_lightning.cli import LightningArgumentParser, LightningCLI

    from evgrasp.data import GraspDataModule, check_classes
    from evgrasp.data.dataset import merged_classes, open_metas
    from evgrasp.training import GraspModule
    from evgrasp.training.callbacks import GraspCheckpoint
    from evgrasp.training.trainer import EvgraspTrainer

    class EvgraspCLI(LightningCLI):
        """The ``source`` stage: train/validate/test one model on frames files.

        Lightning is extended through its public hooks only (``parse_arguments``,
        ``add_arguments_to_parser``, ``before_instantiate_classes``, ``instantiate_trainer``,
        ``after_<subcommand>``); tests/test_lightning_api.py fails loudly if one of them changes.
        """

        stage = "source"
        #: the LightningModule and data module of the stage (a later stage trains a subclass)
        module_class: type = GraspModule
        datamodule_class: type = GraspDataModule
        #: data-module attributes handed to the module (linked on instantiation)
        data_to_model: tuple[str, ...] = DATA_TO_MODEL
        #: where the checkpoint callback looks, by default
        monitor: tuple[str, str] = ("val/loss", "min")

        def __init__(self, args: list[str], quiet: bool = False):
            self.quiet = quiet
            no_exit = {"exit_on_error": False}
            super().__init__(
                self.module_class, self.datamodule_class, args=args, seed_everything_default=0,
                trainer_class=EvgraspTrainer,
                parser_kwargs={**no_exit, **{s: dict(no_exit) for s in SUBCOMMANDS}},
                save_config_kwargs={"overwrite": True},
                trainer_defaults={"enable_progress_bar": stderr_is_terminal() and not quiet,
                                  "enable_model_summary": not quiet, "log_every_n_steps": 10})

        def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
            parser.add_lightning_class_args(GraspCheckpoint, "checkpoint")
            parser.set_defaults({"checkpoint.monitor": self.monitor[0],
                                 "checkpoint.mode": self.monitor[1],
                                 "checkpoint.save_last": True, "checkpoint.filename": "best",
                                 "checkpoint.auto_insert_metric_name": False})
            parser.add_argument("--metrics_json", type=str | None, default=None,
                                help="test: where to write the test metrics (default: beside the "
                                     "checkpoint, <ckpt>.metrics.json, or <log_dir>/metrics.json)")
            parser.add_argument("--stage", type=str, default=self.stage,
                                help="the training stage (also read from a config's top-level "
                                     "'stage' key): " + ", ".join(STAGES))
            parser.link_arguments("model.input_size", "data.input_size")
            for key in self.data_to_model:
                parser.link_arguments(f"data.{key}", f"model.{key}", apply_on="instantiate")

        def parse_arguments(self, parser: LightningArgumentParser, args: Any) -> None:
            super().parse_arguments(parser, args)
            self.check_config()

        def check_config(self) -> None:
            """Check the parsed config before anything is built or printed.

            With --ckpt_path the network is the checkpoint's: its model options replace the
            config's, and the frames' classes must be the checkpoint's. (Lightning then merges
            the checkpoint's hyperparameters into the model section too: the same values.)"""
            sub = self.config.get("subcommand")
            cfg = self.config[sub]
            if cfg.get("stage") not in (None, self.stage):
                raise EvgraspError(f"stage {cfg.stage!r} in the config, but the {self.stage} "
                                   "stage is running (give --stage or one config's stage)")
            self.check_sections(cfg)
            models = self.model_names()
            if cfg.model.model not in models:
                raise EvgraspError(f"unknown {self.model_kind}model {cfg.model.model!r} "
                                   f"(choose from {', '.join(models)})")
            frames = cfg.data.frames
            metas = open_metas([frames] if isinstance(frames, str) else list(frames or []))
            ckpt = cfg.get("ckpt_path")
            if ckpt in ("last", "best", "hpc", "registry"):
                raise EvgraspError(f"--ckpt_path {ckpt}: give the checkpoint file's path")
            self.check_model_config(cfg, metas, ckpt or None)

        def check_sections(self, cfg: Any) -> None:
            """Each section is a mapping, and no option of the module or data module is null
            where its type does not allow None (jsonargparse lets a YAML ``null`` through)."""
            for key in ("trainer", "model", "data", "checkpoint"):
                if key in cfg and not hasattr(cfg.get(key), "get"):
                    raise EvgraspError(f"config: '{key}' must be a mapping of options, got "
                                       f"{type(cfg.get(key)).__name__}")
            for key, cls in (("model", self.module_class), ("data", self.datamodule_class)):
                for name in non_nullable_options(cls):
                    if name in cfg[key] and cfg[key][name] is None:
                        raise EvgraspError(f"config: {key}.{name} must not be null")

        #: what the unknown-model message calls the stage's networks
        model_kind = ""

        @staticmethod
        def model_names() -> list[str]:
            """The stage's registry of networks."""
            from evgrasp.models import MODELS

            return list(MODELS)

        def check_model_config(self, cfg: Any, metas: list, ckpt: str | None) -> None:
            """The stage's own checks; with ``ckpt``, take its model options into ``cfg``."""
            if ckpt is None:
                return
            hp = read_checkpoint_hparams(ckpt)
            for key in CKPT_MODEL_KEYS:
                if key in hp:
                    cfg.model[key] = hp[key]
            cfg.data.input_size = list(hp["input_size"])
            check_classes(merged_classes(metas), hp["class_names"], f"{metas[0].path} vs {ckpt}")
            if metas[0].frame_shape[0] != int(hp.get("in_channels", 3)):
                raise EvgraspError(f"{metas[0].path}: {metas[0].frame_shape[0]} channels, the model "
                                   f"in {ckpt} takes {hp.get('in_channels')}")

        def instantiate_trainer(self, **kwargs: Any) -> Any:
            from pytorch_lightning.utilities.exceptions import MisconfigurationException

            try:  # Lightning checks the trainer options here (accelerator, devices, callbacks)
                trainer = super().instantiate_trainer(**kwargs)
            except (MisconfigurationException, TypeError, ValueError) as exc:
                raise EvgraspError(f"config: trainer: {one_line(str(exc))}") from None
            if self.subcommand != "fit":  # checkpointing is for training only
                trainer.callbacks = [c for c in trainer.callbacks
                                     if not isinstance(c, ModelCheckpoint)]
            return trainer

        def before_instantiate_classes(self) -> None:
            share_logger_version(self.config[self.subcommand].trainer)

        def after_test(self) -> None:
            if not self.trainer.is_global_zero:
                return
            metrics = {k: float(v) for k, v in sorted(self.trainer.callback_metrics.items())
                       if k.startswith("test/")}
            sub = self.config[self.subcommand]
            if sub.get("metrics_json"):
                target = Path(sub.metrics_json)
            elif sub.get("ckpt_path"):
                target = Path(sub.ckpt_path).with_suffix(".metrics.json")
            else:
                target = Path(self.trainer.log_dir or ".") / "metrics.json"
            dm = self.datamodule
            payload = {**{k: (None if math.isnan(v) else v) for k, v in metrics.items()},
                       "checkpoint": sub.get("ckpt_path"), "frames": dm.frames,
                       "n_test_frames": len(dm.splits[getattr(dm, "test_on", "test")]),
                       "split": dm.split, "test_on": getattr(dm, "test_on", "test"),
                       "protocol": dm.protocol}
            with atomic_output(target, force=True) as tmp:
                tmp.write_text(json.dumps(payload, indent=2) + "\n")
            if not self.quiet:
                print(f"evgrasp: test metrics written to {target}", file=sys.stderr)

    return EvgraspCLI


def read_pixel_hparams(path: str | Path) -> dict[str, Any]:
    """The hyperparameters of a PixelGraspModule checkpoint (FormatError if it is not one)."""
    from evgrasp.checkpoint_io import load_weights_only

    ckpt = load_weights_only(path)
    hp = ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None
    if not isinstance(hp, dict) or ckpt.get("evgrasp_task") != PIXEL_TASK:
        what = ("a classifier's checkpoint (CSA-AIncepNet and friends: train and test it without "
                "--stage pixel)" if isinstance(hp, dict) and "class_names" in hp
                else "not an evgrasp pixel-wise grasp checkpoint (no hyperparameters)")
        raise FormatError(path, what)
    return hp


def _build_pixel_cli_class():
    from evgrasp.data.pixel import PixelGraspDataModule
    from evgrasp.training.pixel_module import PixelGraspModule

    base = _build_cli_class()

    class PixelCLI(base):
        """``evgrasp fit --stage pixel`` (or a config with ``stage: pixel``): a pixel-wise grasp
        detector (GR-ConvNet, GG-CNN, ...) on grasp maps, judged by the rectangle metric."""

        stage = "pixel"
        module_class = PixelGraspModule
        datamodule_class = PixelGraspDataModule
        data_to_model = PIXEL_DATA_TO_MODEL
        monitor = ("val/grasp_acc@0.25", "max")

        model_kind = "pixel-wise "

        @staticmethod
        def model_names() -> list[str]:
            from evgrasp.models.grasp import PIXEL_MODELS

            return list(PIXEL_MODELS)

        def check_model_config(self, cfg: Any, metas: list, ckpt: str | None) -> None:
            from evgrasp.models.grasp import check_input_size

            if ckpt is None:
                size = cfg.model.input_size
                try:
                    check_input_size(cfg.model.model, (int(size), int(size)))
                except ValueError as exc:
                    raise EvgraspError(str(exc)) from None
                check_pixel_options(cfg, metas)
                return
            hp = read_pixel_hparams(ckpt)
            for key in PIXEL_CKPT_MODEL_KEYS:
                if key in hp:
                    cfg.model[key] = hp[key]
            # the targets and channels the network was trained with
            cfg.data.input_size = hp["input_size"]
            cfg.data.max_width_px = hp["max_width_px"]
            cfg.data.q_fill = hp.get("q_fill", "third")
            if hp.get("channels"):
                cfg.data.channels = list(hp["channels"])

    return PixelCLI


def _build_transfer_cli_class():
    from evgrasp.training.transfer import build_transfer_cli

    return build_transfer_cli(_build_cli_class())


#: stage name -> factory of its LightningCLI class
STAGES: dict[str, Any] = {"source": _build_cli_class, "transfer": _build_transfer_cli_class,
                          "pixel": _build_pixel_cli_class}


def check_pixel_options(cfg: Any, metas: list) -> None:
    """Build the configured pixel-wise network on the meta device (shapes only, nothing
    allocated), so that an unknown or bad model option is one line before anything starts."""
    import torch

    from evgrasp.models.grasp import build_pixel_model

    channels = cfg.data.get("channels") or [*metas[0].channels, *(
        ["depth"] if metas[0].has_depth else [])]
    options = cfg.model.get("model_options") or {}
    if not isinstance(options, dict):
        raise EvgraspError(f"model.model_options must be a mapping, not {options!r}")
    with torch.device("meta"):
        build_pixel_model(cfg.model.model, len(channels), **options)


def non_nullable_options(cls: type) -> list[str]:
    """The ``__init__`` options of ``cls`` whose type hint does not admit None."""
    hints = typing.get_type_hints(cls.__init__)
    out = []
    for name in inspect.signature(cls.__init__).parameters:
        hint = hints.get(name, Any)
        if hint is Any or hint is type(None):
            continue
        if typing.get_origin(hint) in (typing.Union, types.UnionType) \
                and type(None) in typing.get_args(hint):
            continue
        out.append(name)
    return out


def config_stage(argv: list[str]) -> str | None:
    """The top-level ``stage`` of the ``--config`` files in argv (the last one that sets it)."""
    import yaml

    paths, it = [], iter(argv)
    for arg in it:
        if arg == "--config":
            paths.append(next(it, ""))
        elif arg.startswith("--config="):
            paths.append(arg.split("=", 1)[1])
    stage = None
    for path in paths:
        try:
            data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
        except UnicodeDecodeError as exc:
            raise FormatError(path, f"a config must be UTF-8 text ({exc.reason} at byte "
                                    f"{exc.start})") from None
        except RecursionError:
            raise FormatError(path, "YAML nested too deep to parse") from None
        except (OSError, yaml.YAMLError):
            continue  # the parser reports the file itself, with the line
        if isinstance(data, dict) and isinstance(data.get("stage"), str):
            stage = data["stage"]
    return stage


def _pop_flag(argv: list[str], name: str, takes_value: bool) -> tuple[list[str], str | bool | None]:
    """Remove ``--name VALUE`` / ``--name=VALUE`` (or a bare ``--name``) from argv."""
    out, value = [], None
    it = iter(argv)
    for arg in it:
        if arg == name:
            value = next(it, None) if takes_value else True
            if takes_value and value is None:
                raise EvgraspError(f"{name} needs a value")
        elif takes_value and arg.startswith(name + "="):
            value = arg.split("=", 1)[1]
        else:
            out.append(arg)
    return out, value


def run_lightning(argv: list[str]) -> int:
    """Run ``evgrasp fit|validate|test ARGS`` (argv starts with the subcommand); exit status."""
    argv = list(argv)
    if not argv or argv[0] not in SUBCOMMANDS:
        raise EvgraspError(f"expected one of {', '.join(SUBCOMMANDS)}")
    rest, stage = _pop_flag(argv[1:], "--stage", takes_value=True)
    rest, quiet = _pop_flag(rest, "--quiet", takes_value=False)
    in_config = config_stage(rest)
    if stage and in_config and stage != in_config:
        raise EvgraspError(f"--stage {stage}, but the config's stage is {in_config!r}")
    stage = stage or in_config or "source"
    if stage not in STAGES:
        raise EvgraspError(f"unknown --stage {stage!r} (choose from {', '.join(STAGES)})")
    cli_class = STAGES[stage]()
    if quiet:  # after the import above: importing pytorch_lightning resets its logger to INFO
        for name in ("pytorch_lightning", "lightning.pytorch", "lightning_fabric"):
            logging.getLogger(name).setLevel(logging.WARNING)
    # DDP re-launches the command line in sys.argv for every further process: it must be this one
    saved_argv = sys.argv
    sys.argv = [saved_argv[0] if saved_argv else "evgrasp", *argv]
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
            # noise that tells the user nothing: Lightning 2.6's own use of a torch API that
            # torch 2.13 deprecates, and the notice that a config's optimizer/lr_scheduler
            # replace the module's default optimiser (which is what configs/demo.yaml asks for)
            warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)`")
            warnings.filterwarnings("ignore", message=r"`\w+\.configure_optimizers` will be "
                                                      r"overridden by")
            if argv[0] != "fit":  # test/validate drop the training callbacks on purpose
                warnings.filterwarnings("ignore", message="Be aware that when using `ckpt_path`")
            cli_class([argv[0], *rest], quiet=bool(quiet))
    except ArgumentError as exc:
        raise EvgraspError(one_line(str(exc))) from None
    except SystemExit as exc:
        from pytorch_lightning.utilities.exceptions import SIGTERMException

        if isinstance(exc, SIGTERMException):
            print(f"evgrasp: {argv[0]} stopped by SIGTERM", file=sys.stderr)
            return 143
        if exc.code not in (0, None):
            raise EvgraspError(f"{argv[0]}: invalid arguments (see `evgrasp {argv[0]} --help`)") from None
        return 0
    finally:
        sys.argv = saved_argv
    return 0
