"""Synthetic DAVIS346 grasp recordings: the embedded default dataset.

>>> from evgrasp.synth import SynthOptions, generate_dataset
>>> generate_dataset("synth_out", SynthOptions(classes=10, seconds=2.0, seed=0))

A procedural object per class on a table, seen from a camera that approaches, pans and
rotates; each recording has its own look (light level and gradient, speed profile, camera
tilt, table cover, distractor objects, sensor biases and noise); a per-pixel DVS model turns
the rendered log intensity into events; grasp rectangles fixed to the object give labels at
1 kHz.
"""

from evgrasp.synth.dvs import DvsParams, DvsSimulator
from evgrasp.synth.generate import (
    CAMERA,
    GENERATOR,
    SYNTH_VERSION,
    RecordingSpec,
    SynthOptions,
    SynthRecording,
    dvs_params,
    generate_dataset,
    plan,
    write_one,
)
from evgrasp.synth.look import PLAIN, Look, draw_look
from evgrasp.synth.objects import Distractor, ObjectClass, make_class, make_classes, make_distractor
from evgrasp.synth.scene import SENSOR_SIZE, Scene, Trajectory, make_trajectory

__all__ = ["CAMERA", "GENERATOR", "PLAIN", "SENSOR_SIZE", "SYNTH_VERSION", "Distractor",
           "DvsParams", "DvsSimulator", "Look", "ObjectClass", "RecordingSpec", "Scene",
           "SynthOptions", "SynthRecording", "Trajectory", "draw_look", "dvs_params",
           "generate_dataset", "make_class", "make_classes", "make_distractor",
           "make_trajectory", "plan", "write_one"]
