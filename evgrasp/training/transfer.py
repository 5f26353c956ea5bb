"""Transfer learning (seed 004, section II-F, Fig. 4): reuse a source model's shared layers.

A model trained on one dataset (E-Grasp, 91 classes) is carried to another (Neuro-Grasp, 151
classes): its weights are read from the source checkpoint (``torch.load(weights_only=True)``,
nothing is unpickled), every tensor whose name and shape fit the target is copied, the shared
layers (``net.backbone``: everything before the heads) are frozen, the box head keeps its
trained weights and the classification layer (the last linear layer of ``net.cls_head``) is new,
sized for the target's classes. Only the heads are trained, unless ``unfreeze_at_epoch`` is set:
from that epoch on the backbone trains too, at ``backbone_lr_factor`` x the heads' learning rate.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytorch_lightning as pl
import torch
from pytorch_lightning.callbacks import BaseFinetuning
from torch import nn

from evgrasp.checkpoint_io import load_weights_only
from evgrasp.errors import EvgraspError, FormatError
from evgrasp.training.module import GraspModule, adam

SHARED = "net.backbone."


@dataclass
class TransferReport:
    """What :func:`transfer_weights` did, tensor by tensor (full state-dict names)."""

    source: str
    loaded: list[str] = field(default_factory=list)
    new: list[str] = field(default_factory=list)         # target tensors left as initialised
    mismatched: list[str] = field(default_factory=list)  # same name, other shape (not loaded)
    unexpected: list[str] = field(default_factory=list)  # source tensors the target lacks
    source_classes: int | None = None

    def summary(self) -> str:
        """One line for the log: counts, then the names of what was not loaded."""
        parts = [f"transfer from {self.source}: {len(self.loaded)} tensors loaded "
                 f"({sum(k.startswith(SHARED) for k in self.loaded)} shared, frozen)"]
        for label, keys in (("new", self.new), ("shape mismatch", self.mismatched),
                            ("unexpected", self.unexpected)):
            if keys:
                shown = ", ".join(keys[:6]) + (f", ... ({len(keys)} in all)" if len(keys) > 6 else "")
                parts.append(f"{label}: {shown}")
        return "; ".join(parts)


def read_source_state(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The weights (``net.``-prefixed names) and hyperparameters of a source checkpoint.

    Accepts a Lightning checkpoint of a :class:`GraspModule` or a bare ``state_dict`` of the
    network (names ``backbone.*``, ``cls_head.*``, ``box_head.*``); read with
    ``weights_only=True``, so a file holding arbitrary Python objects is refused.
    """
    path = Path(path)
    if not path.is_file():
        raise EvgraspError(f"{path}: no such source checkpoint (--transfer.source)")
    ckpt = load_weights_only(path)
    if not isinstance(ckpt, dict):
        raise FormatError(path, "not a checkpoint (no state_dict)")
    state = ckpt.get("state_dict", ckpt)
    hparams = ckpt.get("hyper_parameters") or {}
    if not isinstance(state, dict) or not state or \
            not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise FormatError(path, "not a checkpoint (no state_dict of tensors)")
    if not any(k.startswith("net.") for k in state):
        state = {f"net.{k}": v for k, v in state.items()}
    return dict(state), dict(hparams) if isinstance(hparams, dict) else {}


def classifier_prefix(module: GraspModule) -> str | None:
    """State-dict prefix of the classification layer (the last ``nn.Linear`` of the class head)."""
    head = getattr(module.net, "cls_head", None)
    if head is None:
        return None
    names = [n for n, m in head.named_modules() if isinstance(m, nn.Linear)]
    return f"net.cls_head.{names[-1]}." if names else None


def shared_layers(module: GraspModule) -> nn.Module:
    """The layers shared by the two heads: the network's ``backbone``."""
    backbone = getattr(getattr(module, "net", None), "backbone", None)
    if not isinstance(backbone, nn.Module):
        raise EvgraspError(f"{type(module).__name__} has no net.backbone to transfer")
    return backbone


def _match(source: str | Path, state: dict[str, torch.Tensor], hparams: dict[str, Any],
           target: dict[str, torch.Tensor], target_hp: dict[str, Any], skip: str | None,
           ) -> tuple[TransferReport, dict[str, torch.Tensor]]:
    """Which source tensors go where; an :class:`EvgraspError` when the shared layers differ."""
    src_size, size = hparams.get("input_size"), target_hp.get("input_size")
    if src_size is not None and size is not None and list(src_size) != list(size):
        raise EvgraspError(f"{source}: the source was trained at input size {list(src_size)}, "
                           f"this model is {list(size)}; its heads would not fit (set "
                           f"--model.input_size '{list(src_size)}')")
    report = TransferReport(str(source), source_classes=hparams.get("num_classes"))
    chosen: dict[str, torch.Tensor] = {}
    for key, value in target.items():
        src = state.get(key)
        if (skip and key.startswith(skip)) or src is None:
            report.new.append(key)
        elif tuple(src.shape) != tuple(value.shape):
            report.mismatched.append(f"{key} {tuple(src.shape)} vs {tuple(value.shape)}")
        else:
            chosen[key] = src
            report.loaded.append(key)
    report.unexpected = [k for k in state if k not in target]
    shared = [k for k in target if k.startswith(SHARED)]
    bad = [k for k in shared if k not in chosen] + [k for k in report.unexpected if k.startswith(SHARED)]
    if not shared or bad:
        detail = next((m for m in report.mismatched if m.startswith(SHARED)), None) or (
            f"{bad[0]} {'only in the source' if bad and bad[0] in state else 'missing'}"
            if bad else "no net.backbone")
        raise EvgraspError(
            f"{source}: incompatible source backbone: source model {hparams.get('model', '?')!r} "
            f"(in_channels {hparams.get('in_channels', '?')}), this model "
            f"{target_hp.get('model')!r} (in_channels {target_hp.get('in_channels')}); "
            f"{len(bad)} shared tensors differ, first: {detail}")
    return report, chosen


def check_source(source: str | Path, model: str, in_channels: int,
                 input_size: Sequence[int]) -> TransferReport:
    """Check, before anything is built or trained, that ``source`` can seed a ``model`` taking
    ``in_channels`` x ``input_size`` frames (the class count does not matter); its report."""
    from evgrasp.models import build_model

    state, hparams = read_source_state(source)
    net = build_model(model, int(hparams.get("num_classes", 1)), int(in_channels), input_size)
    target = {f"net.{k}": v for k, v in net.state_dict().items()}
    hp = {"model": model, "in_channels": int(in_channels), "input_size": [int(v) for v in input_size]}
    return _match(source, state, hparams, target, hp, None)[0]


def transfer_weights(module: GraspModule, source: str | Path,
                     keep_classifier: bool = False) -> TransferReport:
    """Copy the source checkpoint's tensors into ``module`` where name and shape agree.

    The classification layer is left as initialised (new, for the target's classes) unless
    ``keep_classifier``. Every shared-layer tensor must be present with the same shape: a
    source whose backbone differs is an :class:`EvgraspError` and nothing is copied.
    """
    state, hparams = read_source_state(source)
    target = module.state_dict()
    skip = None if keep_classifier else classifier_prefix(module)
    report, chosen = _match(source, state, hparams, target, dict(module.hparams), skip)
    with torch.no_grad():
        for key, value in chosen.items():
            target[key].copy_(value.to(target[key].dtype))
    return report


class SharedLayersFinetuning(BaseFinetuning):
    """Load the source weights, freeze the shared layers, optionally unfreeze them later.

    Args:
        source: the source checkpoint (not read when fit resumes from ``--ckpt_path``: the
            weights then come from that checkpoint).
        unfreeze_at_epoch: epoch (0-based) from which the shared layers train too; None keeps
            them frozen throughout.
        backbone_lr_factor: learning rate of the unfrozen shared layers, relative to the heads'.
        keep_classifier: keep the source's classification layer (same class count only)
            instead of a new one.
        verbose: print the one-line load report on stderr.
    """

    def __init__(self, source: str | None = None, unfreeze_at_epoch: int | None = None,
                 backbone_lr_factor: float = 0.1, keep_classifier: bool = False,
                 verbose: bool = True):
        super().__init__()
        if unfreeze_at_epoch is not None and unfreeze_at_epoch < 0:
            raise EvgraspError(f"--transfer.unfreeze_at_epoch must be >= 0, got {unfreeze_at_epoch}")
        if not backbone_lr_factor > 0:
            raise EvgraspError(f"--transfer.backbone_lr_factor must be > 0, got {backbone_lr_factor}")
        self.source = source
        self.unfreeze_at_epoch = unfreeze_at_epoch
        self.backbone_lr_factor = float(backbone_lr_factor)
        self.keep_classifier = bool(keep_classifier)
        self.verbose = verbose
        self.report: TransferReport | None = None
        self.unfrozen = False
        #: set when fit resumes from a checkpoint (its weights replace the source's anyway)
        self.resuming = False

    def load_source(self, pl_module: GraspModule) -> TransferReport:
        """Copy the source weights into the module (once); the report is kept in ``self.report``."""
        if self.report is None:
            if not self.source:
                raise EvgraspError("the transfer stage needs --transfer.source SOURCE.ckpt "
                                   "(or --ckpt_path to resume a transfer run)")
            self.report = transfer_weights(pl_module, self.source, self.keep_classifier)
            if self.verbose:
                print(f"evgrasp: {self.report.summary()}", file=sys.stderr)
        return self.report

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if stage == "fit" and not self.resuming:
            self.load_source(pl_module)
        super().setup(trainer, pl_module, stage)

    def freeze_before_training(self, pl_module: pl.LightningModule) -> None:
        self.freeze(shared_layers(pl_module), train_bn=False)

    def finetune_function(self, pl_module: pl.LightningModule, epoch: int,
                          optimizer: torch.optim.Optimizer) -> None:
        if self.unfreeze_at_epoch is not None and epoch >= self.unfreeze_at_epoch and not self.unfrozen:
            self.unfreeze_and_add_param_group(shared_layers(pl_module), optimizer,
                                              initial_denom_lr=1.0 / self.backbone_lr_factor,
                                              train_bn=True)
            self.unfrozen = True

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        super().on_fit_start(trainer, pl_module)  # a resumed run gets its param groups back
        if self.unfrozen:  # resumed after the unfreeze epoch: the backbone trains again
            self.make_trainable(shared_layers(pl_module))

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "unfrozen": self.unfrozen}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.unfrozen = bool(state_dict.get("unfrozen", False))
        super().load_state_dict(state_dict)


class TransferGraspModule(GraspModule):
    """GraspModule whose optimiser holds only the trainable parameters (the frozen shared layers
    join later as their own parameter group, see :class:`SharedLayersFinetuning`). Its
    checkpoints are plain GraspModule checkpoints."""

    def configure_optimizers(self) -> torch.optim.Optimizer:
        trainable = [p for p in self.parameters() if p.requires_grad]
        if not trainable:
            raise EvgraspError("nothing to train: every parameter is frozen")
        return adam(trainable, self.hparams.lr)


def build_transfer_cli(base: type) -> type:
    """The ``transfer`` stage's LightningCLI class, built on the ``source`` stage's ``base``."""
    from pytorch_lightning.cli import LightningArgumentParser

    from evgrasp.data.dataset import open_metas
    from evgrasp.training.curves import IoUCurve

    class TransferCLI(base):
        """``evgrasp fit --stage transfer``: fine-tune the heads of a source model on new data."""

        stage = "transfer"
        module_class = TransferGraspModule

        def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
            super().add_arguments_to_parser(parser)
            parser.add_lightning_class_args(SharedLayersFinetuning, "transfer")
            parser.add_lightning_class_args(IoUCurve, "iou_curve")
            parser.set_defaults({"transfer.verbose": not self.quiet})

        def check_config(self) -> None:
            super().check_config()
            # fail before anything is built or printed: check the source against the config
            cfg = self.config[self.config.get("subcommand")]
            if self.config.get("subcommand") != "fit" or cfg.get("ckpt_path"):
                return
            if not cfg.transfer.get("source"):
                raise EvgraspError("the transfer stage needs --transfer.source SOURCE.ckpt "
                                   "(or --ckpt_path to resume a transfer run)")
            frames = cfg.data.frames
            metas = open_metas([frames] if isinstance(frames, str) else list(frames or []))
            check_source(cfg.transfer.source, cfg.model.model, metas[0].frame_shape[0],
                         cfg.model.input_size)

        def before_fit(self) -> None:
            finetuning = self.config_init[self.subcommand]["transfer"]
            if self.config[self.subcommand].get("ckpt_path"):
                finetuning.resuming = True  # the weights come from that checkpoint
            parent = getattr(super(), "before_fit", None)
            if callable(parent):
                parent()

    return TransferCLI
