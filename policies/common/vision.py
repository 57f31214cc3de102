"""A small ResNet-style image encoder, trained from scratch (ACT and Diffusion Policy).

ACT and DP normally start from an ImageNet ResNet-18. No pretrained weights can be downloaded
here (and torchvision does not load beside the CPU torch wheel), so both baselines use this
compact residual CNN, initialised randomly and trained end to end with the policy. GroupNorm
replaces BatchNorm, as Diffusion Policy recommends when training vision encoders with small
batches. ``docs/baselines.md`` records this deviation.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def images_to_tensor(images: torch.Tensor) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float (..., 3, H, W) in [-1, 1]."""
    x = images.float() / 127.5 - 1.0
    return x.movedim(-1, -3)


def random_shift(images: torch.Tensor, pad: int = 4) -> torch.Tensor:
    """DrQ-style augmentation: replicate-pad and crop back at a random offset per image.

    It is the cheap stand-in for the random crops ACT/DP use, keeping the image size fixed.
    """
    if pad <= 0:
        return images
    n, _, h, w = images.shape
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    dx = torch.randint(0, 2 * pad + 1, (n,), device=images.device)
    dy = torch.randint(0, 2 * pad + 1, (n,), device=images.device)
    rows = (torch.arange(h, device=images.device)[None] + dy[:, None])  # (n, h)
    cols = (torch.arange(w, device=images.device)[None] + dx[:, None])  # (n, w)
    idx = torch.arange(n, device=images.device)[:, None, None]
    return padded.permute(0, 2, 3, 1)[idx, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2)


class ResidualBlock(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(min(8, out_ch), out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(min(8, out_ch), out_ch)
        self.skip = (nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False),
                                   nn.GroupNorm(min(8, out_ch), out_ch))
                     if stride != 1 or in_ch != out_ch else nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(h)) + self.skip(x))


class SpatialSoftmax(nn.Module):
    """Expected (x, y) image location of each of ``num_keypoints`` learned heatmaps (DP/robomimic
    pooling: keeps *where* things are, which global average pooling throws away)."""

    def __init__(self, in_ch: int, num_keypoints: int) -> None:
        super().__init__()
        self.heatmaps = nn.Conv2d(in_ch, num_keypoints, 1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        maps = self.heatmaps(features)
        n, k, h, w = maps.shape
        attention = maps.flatten(2).softmax(-1).view(n, k, h, w)
        ys = torch.linspace(-1, 1, h, device=features.device)
        xs = torch.linspace(-1, 1, w, device=features.device)
        expected_x = (attention.sum(2) * xs).sum(-1)
        expected_y = (attention.sum(3) * ys).sum(-1)
        return torch.cat([expected_x, expected_y], dim=-1)  # (n, 2k)


class ImageEncoder(nn.Module):
    """Residual CNN: a stride-2 stem and stride-2 stages (output stride 2 ** (1 + len(widths)).

    ``feature_map`` feeds ACT's transformer (one token per cell); ``forward`` gives DP its
    per-image vector through spatial-softmax keypoints.
    """

    def __init__(self, widths: tuple[int, ...] = (32, 64, 128), out_dim: int = 64,
                 num_keypoints: int = 32) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, widths[0], 5, stride=2, padding=2, bias=False),
                                  nn.GroupNorm(min(8, widths[0]), widths[0]), nn.ReLU())
        stages = []
        for w_in, w_out in zip((widths[0], *widths[:-1]), widths, strict=True):
            stages.append(ResidualBlock(w_in, w_out, stride=2))
        self.stages = nn.Sequential(*stages)
        self.channels = widths[-1]
        self.pool = SpatialSoftmax(widths[-1], num_keypoints)
        self.project = nn.Linear(2 * num_keypoints, out_dim)
        self.out_dim = out_dim

    def feature_map(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) float -> (N, C, H / s, W / s)."""
        return self.stages(self.stem(images))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) float -> (N, out_dim)."""
        return self.project(self.pool(self.feature_map(images)))
