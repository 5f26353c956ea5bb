"""EvgraspTrainer: Lightning's Trainer with ``precision="auto"`` resolved from the hardware."""

from __future__ import annotations

import sys
from typing import Any

import pytorch_lightning as pl
from pytorch_lightning.plugins import CheckpointIO, TorchCheckpointIO
from pytorch_lightning.utilities import rank_zero_info, rank_zero_only

from evgrasp.hardware import Choice, cpu_info, cuda_info, resolve_training_precision
from evgrasp.utils import atomic_output


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's ``TorchCheckpointIO`` writing each checkpoint under a temporary name and
    renaming it when complete: a process killed while saving leaves the previous file intact,
    and no reader ever sees a checkpoint half-written (Lightning's own truncates and rewrites
    the file in place). Remote paths (``s3://`` ...) are left to Lightning."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any = None
                        ) -> None:
        if "://" in str(path):
            return super().save_checkpoint(checkpoint, path, storage_options)
        with atomic_output(path, force=True) as tmp:
            super().save_checkpoint(checkpoint, tmp, storage_options)


class EvgraspTrainer(pl.Trainer):
    """A ``pl.Trainer`` whose ``precision`` may be ``"auto"`` (the default).

    auto resolves at start-up to what the hardware runs natively (see
    :func:`evgrasp.hardware.resolve_training_precision`): bf16-mixed on CUDA devices with bf16
    and on CPUs with AMX-BF16 / AVX512-BF16, 16-mixed on older CUDA devices, 32-true otherwise.
    The choice and its reason are printed once and kept in :attr:`precision_choice` (the
    :class:`~evgrasp.training.GraspModule` stores them in its hyperparameters). Every other
    argument is Lightning's.

    Checkpoints are saved through :class:`AtomicCheckpointIO` unless ``plugins`` bring their own
    ``CheckpointIO``.

    Args:
        precision: ``auto`` (bf16-mixed where the hardware computes bf16, 16-mixed on older
            CUDA devices, else 32-true) or any of Lightning's values (32-true, bf16-mixed, ...).
        accelerator: Lightning's (``auto``, ``cpu``, ``gpu``, ``cuda``, ...).
    """

    def __init__(self, *, precision: str | int | None = "auto", accelerator: str = "auto",
                 plugins: Any = None, **kwargs: Any) -> None:
        accel = accelerator if isinstance(accelerator, str) else type(accelerator).__name__
        choice = resolve_training_precision(precision, accel.lower(), cpu_info(), _cuda(accel))
        if choice.emulated:
            _warn(f"precision {choice.value}: {choice.reason}")
        self.precision_choice: Choice = choice
        plugins = [] if plugins is None else list(plugins) if isinstance(plugins, (list, tuple)) \
            else [plugins]
        if not any(isinstance(p, CheckpointIO) for p in plugins):
            plugins.append(AtomicCheckpointIO())
        super().__init__(precision=choice.value, accelerator=accelerator, plugins=plugins,
                         **kwargs)
        rank_zero_info(f"evgrasp: precision {choice.value} ({choice.reason})")


def _cuda(accelerator: str):
    """The CUDA device facts when the accelerator may be CUDA (no CUDA query for ``cpu``)."""
    return None if accelerator.lower() == "cpu" else cuda_info()


@rank_zero_only
def _warn(message: str) -> None:
    print(f"evgrasp: warning: {message}", file=sys.stderr, flush=True)
