"""``evgrasp fit|validate|test``: LightningCLI over GraspModule and GraspDataModule.

``run_lightning(argv)`` picks the CLI class of the ``--stage`` (default ``source``: train on one
dataset; a later stage, e.g. ``transfer``, registers its own subclass in :data:`STAGES`), runs
it, and turns every parse error or bad input into one :class:`EvgraspError` line (exit 2).
"""

from __future__ import annotations

import json
import logging
import math
import pydoc
import sys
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


def read_checkpoint_hparams(path: str | Path) -> dict[str, Any]:
    """The hyperparameters stored in a GraspModule checkpoint (FormatError if it is not one)."""
    from evgrasp.checkpoint_io import load_weights_only

    ckpt = load_weights_only(path)
    hp = ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None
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
        #: the LightningModule of the stage (a later stage trains a subclass)
        module_class: type = GraspModule

        def __init__(self, args: list[str], quiet: bool = False):
            self.quiet = quiet
            no_exit = {"exit_on_error": False}
            super().__init__(
                self.module_class, GraspDataModule, args=args, seed_everything_default=0,
                trainer_class=EvgraspTrainer,
                parser_kwargs={**no_exit, **{s: dict(no_exit) for s in SUBCOMMANDS}},
                save_config_kwargs={"overwrite": True},
                trainer_defaults={"enable_progress_bar": stderr_is_terminal() and not quiet,
                                  "enable_model_summary": not quiet, "log_every_n_steps": 10})

        def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
            parser.add_lightning_class_args(GraspCheckpoint, "checkpoint")
            parser.set_defaults({"checkpoint.monitor": "val/loss", "checkpoint.mode": "min",
                                 "checkpoint.save_last": True, "checkpoint.filename": "best",
                                 "checkpoint.auto_insert_metric_name": False})
            parser.add_argument("--metrics_json", type=str | None, default=None,
                                help="test: where to write the test metrics (default: beside the "
                                     "checkpoint, <ckpt>.metrics.json, or <log_dir>/metrics.json)")
            parser.link_arguments("model.input_size", "data.input_size")
            for key in DATA_TO_MODEL:
                parser.link_arguments(f"data.{key}", f"model.{key}", apply_on="instantiate")

        def parse_arguments(self, parser: LightningArgumentParser, args: Any) -> None:
            super().parse_arguments(parser, args)
            self.check_config()

        def check_config(self) -> None:
            """Check the parsed config before anything is built or printed.

            With --ckpt_path the network is the checkpoint's: its model options replace the
            config's, and the frames' classes must be the checkpoint's. (Lightning then merges
            the checkpoint's hyperparameters into the model section too: the same values.)"""
            from evgrasp.models import MODELS

            sub = self.config.get("subcommand")
            cfg = self.config[sub]
            if cfg.model.model not in MODELS:
                raise EvgraspError(f"unknown model {cfg.model.model!r} (choose from {', '.join(MODELS)})")
            frames = cfg.data.frames
            metas = open_metas([frames] if isinstance(frames, str) else list(frames or []))
            ckpt = cfg.get("ckpt_path")
            if not ckpt:
                return
            if ckpt in ("last", "best", "hpc", "registry"):
                raise EvgraspError(f"--ckpt_path {ckpt}: give the checkpoint file's path")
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
            trainer = super().instantiate_trainer(**kwargs)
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
                       "n_test_frames": len(dm.splits[dm.test_on]),
                       "split": dm.split, "test_on": dm.test_on, "protocol": dm.protocol}
            with atomic_output(target, force=True) as tmp:
                tmp.write_text(json.dumps(payload, indent=2) + "\n")
            if not self.quiet:
                print(f"evgrasp: test metrics written to {target}", file=sys.stderr)

    return EvgraspCLI


def _build_transfer_cli_class():
    from evgrasp.training.transfer import build_transfer_cli

    return build_transfer_cli(_build_cli_class())


#: stage name -> factory of its LightningCLI class
STAGES: dict[str, Any] = {"source": _build_cli_class, "transfer": _build_transfer_cli_class}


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
    stage = stage or "source"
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
