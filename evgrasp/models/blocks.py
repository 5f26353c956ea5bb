"""Building blocks of CSA-AIncepNet (seed 004, sections II-C to II-E and Table I).

Every convolution and pooling uses Keras' "same" padding, as Table I says: with odd kernels
``padding = k // 2`` gives ``ceil(n / stride)`` output pixels, exactly what "same" gives.
"""

from __future__ import annotations

import torch
from torch import nn


def conv_relu(in_channels: int, out_channels: int, kernel_size: int, stride: int = 1) -> nn.Sequential:
    """Conv2D with "same" padding followed by ReLU (every convolution of Table I)."""
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding=kernel_size // 2),
        nn.ReLU(inplace=True),
    )


def max_pool(stride: int) -> nn.MaxPool2d:
    """3 x 3 max-pooling with "same" padding (MaxPool1/2/3 with stride 2, the branch pool with 1)."""
    return nn.MaxPool2d(3, stride, padding=1)


class AdaptiveInception(nn.Module):
    """Four parallel branches concatenated along channels (Eqs. 8-12, Fig. 2).

    1x1 conv; 1x1 reduce -> 3x3 conv; 1x1 reduce -> 5x5 conv; 3x3 max-pool -> 1x1 projection.
    Output channels: ``c1 + c3 + c5 + pool_proj``; the spatial size is kept.
    """

    def __init__(self, in_channels: int, c1: int, c3_reduce: int, c3: int, c5_reduce: int, c5: int,
                 pool_proj: int):
        super().__init__()
        self.branch1 = conv_relu(in_channels, c1, 1)
        self.branch3 = nn.Sequential(conv_relu(in_channels, c3_reduce, 1), conv_relu(c3_reduce, c3, 3))
        self.branch5 = nn.Sequential(conv_relu(in_channels, c5_reduce, 1), conv_relu(c5_reduce, c5, 5))
        self.branch_pool = nn.Sequential(max_pool(1), conv_relu(in_channels, pool_proj, 1))
        self.out_channels = c1 + c3 + c5 + pool_proj

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.branch1(x), self.branch3(x), self.branch5(x), self.branch_pool(x)], dim=1)


class ChannelSharpeningAttention(nn.Module):
    """Channel re-weighting (Eqs. 13-17, Fig. 3).

    Global average and global max pooling over H, W, concatenated (2C), a 1x1 convolution back to
    C channels, a sigmoid, and a channel-wise product with the input.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.channels = channels
        self.conv = nn.Conv2d(2 * channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = torch.cat([x.mean(dim=(2, 3), keepdim=True), x.amax(dim=(2, 3), keepdim=True)], dim=1)
        return x * torch.sigmoid(self.conv(pooled))


class SpatialAttention(nn.Module):
    """Spatial attention for ablation M3: per-pixel mean and max over channels (2 maps) -> 7x7 conv
    -> sigmoid -> pixel-wise product with the input (the spatial branch of CBAM, Woo et al. 2018).
    """

    def __init__(self, kernel_size: int = 7):
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel_size, padding=kernel_size // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = torch.cat([x.mean(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)], dim=1)
        return x * torch.sigmoid(self.conv(pooled))


#: Table I: the two adaptive inception modules (c1, c3_reduce, c3, c5_reduce, c5, pool_proj)
INCEPTION_1 = (64, 96, 128, 16, 32, 32)    # 256 channels
INCEPTION_2 = (128, 128, 192, 32, 96, 64)  # 480 channels
