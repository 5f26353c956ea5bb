"""Synthetic DAVIS346 grasp recordings: the embedded default dataset.

>>> from evgrasp.synth import SynthOptions, generate_dataset
>>> generate_dataset("synth_out", SynthOptions(classes=10, seconds=2.0, seed=0))

A procedural object per class on a textured table, seen from a camera that approaches, pans
and rotates; a per-pixel DVS model turns the rendered log intensity into events; grasp
rectangles fixed to the object give labels at 1 kHz.
"""

from evgrasp.synth.dvs import DvsParams, DvsSimulator
from evgrasp.synth.generate import (
    CAMERA,
    SYNTH_VERSION,
    RecordingSpec,
    SynthOptions,
    SynthRecording,
    dvs_params,
    generate_dataset,
    plan,
    write_one,
)
from evgrasp.synth.objects import ObjectClass, make_class, make_classes
from evgrasp.synth.scene import SENSOR_SIZE, Scene, Trajectory, make_trajectory

__all__ = ["CAMERA", "SENSOR_SIZE", "SYNTH_VERSION", "DvsParams", "DvsSimulator", "ObjectClass",
           "RecordingSpec", "Scene", "SynthOptions", "SynthRecording", "Trajectory",
           "dvs_params", "generate_dataset", "make_class", "make_classes", "make_trajectory",
           "plan", "write_one"]
