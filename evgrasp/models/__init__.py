"""Plain ``nn.Module`` models: CSA-AIncepNet, its ablations and a registry (``build_model``)."""

from evgrasp.models.blocks import AdaptiveInception, ChannelSharpeningAttention, SpatialAttention
from evgrasp.models.csa_aincepnet import CSAAIncepNet, GraspNet
from evgrasp.models.registry import MODELS, build_model

__all__ = ["MODELS", "AdaptiveInception", "CSAAIncepNet", "ChannelSharpeningAttention", "GraspNet",
           "SpatialAttention", "build_model"]
