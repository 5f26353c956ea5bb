"""Datasets and the LightningDataModule over frames files."""

from evgrasp.data.datamodule import GraspDataModule, check_classes, split_indices
from evgrasp.data.dataset import FrameLabels, FramesDataset, load_labels

__all__ = ["FrameLabels", "FramesDataset", "GraspDataModule", "check_classes", "load_labels",
           "split_indices"]
