"""Inference: a trained model (.ckpt or .onnx) turned into class and grasp box per window.

``Predictor.from_checkpoint(path)`` loads either kind (checkpoints safely, never unpickling
objects); ``export_onnx`` writes the deployable ONNX file; ``run_stream`` classifies a live or
replayed event stream in real time.
"""

from evgrasp.inference.predictor import Predictions, Predictor, TorchBackend, preprocess
from evgrasp.inference.spec import InferenceWarning, ModelSpec

__all__ = ["InferenceWarning", "ModelSpec", "Predictions", "Predictor", "TorchBackend",
           "preprocess"]
