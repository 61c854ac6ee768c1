"""The encoders of the learned policies: the light PointNet and the heightmap CNN (docs/method/policies.md).

The placement network (:class:`~packbench.learned.networks.CandidateQNet`) and the ordering
network (:class:`~packbench.learned.ordering.OrderQNet`) encode the object clouds and the
container heightmap with these same modules, so both read their inputs the same way.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["PointNet", "HeightmapCNN", "mlp", "conv_stack", "map_features"]


def mlp(sizes: list[int]) -> nn.Sequential:
    """``Linear, ReLU`` pairs through the widths ``sizes`` (ReLU after the last layer too)."""
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class PointNet(nn.Sequential):
    """The light PointNet of the method: a shared per-point MLP with ReLU, then a max pool.

    The feature does not depend on the order or the number of points. It is an
    ``nn.Sequential`` of ``Linear, ReLU`` pairs, so its parameters are named ``0.weight``,
    ``2.weight``, ... (what checkpoints of ``CandidateQNet`` hold under ``pointnet.``).

    Args:
        channels: widths of the shared MLP, e.g. ``(64, 128)``; the input is 3 (x, y, z).
    """

    def __init__(self, channels: tuple[int, ...]):
        sizes = [3, *channels]
        super().__init__(*mlp(sizes))
        self.out_dim = sizes[-1]

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """(..., P, 3) normalised points -> (..., channels[-1]) features (max over the P points).

        Identical clouds in one call are encoded once: a learner batch holds the same (object,
        pose) in many rows and buffer slots (BlockOut has 23 poses), and the replay's cloud
        provider gives each key one subsample per batch, so this is where most of the
        ordering network's update time goes otherwise.
        """
        lead, n_points = points.shape[:-2], points.shape[-2]
        flat = points.reshape(-1, n_points, points.shape[-1])
        if flat.shape[0] > 1:
            unique, inverse = torch.unique(flat.reshape(flat.shape[0], -1), dim=0, return_inverse=True)
            if unique.shape[0] < flat.shape[0]:
                feats = self._encode(unique.reshape(-1, n_points, flat.shape[-1]))
                return feats[inverse].reshape(*lead, self.out_dim)
        return self._encode(flat).reshape(*lead, self.out_dim)

    def _encode(self, points: torch.Tensor) -> torch.Tensor:
        # max() (with indices) back-propagates as a scatter; amax() would build an equality
        # mask over the whole (..., P, C) activation, several times slower on CPU.
        return super().forward(points).max(dim=-2).values


def map_features(x: torch.Tensor, convs: tuple[nn.Conv2d, nn.Conv2d, nn.Conv2d], fc: nn.Linear,
                  pool: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The heightmap CNN's computation, shared by :class:`HeightmapCNN` and ``CandidateQNet``.

    Args:
        x: (B, nx, ny) heightmap divided by the bin height Sz.
        convs: three 3x3 convolutions (strides 1, 2, 2).
        fc: linear layer from the pooled map to the feature.
        pool: adaptive average-pool size (any map size works).

    Returns:
        f_h (B, fc.out_features) after ReLU, and the stride-2 feature map after the second conv.
    """
    x = F.relu(convs[0](x.unsqueeze(1)), inplace=True)
    mid = F.relu(convs[1](x), inplace=True)
    x = F.relu(convs[2](mid), inplace=True)
    x = F.adaptive_avg_pool2d(x, pool).flatten(1)
    return F.relu(fc(x), inplace=True), mid


def conv_stack(channels: tuple[int, int, int]) -> tuple[nn.Conv2d, nn.Conv2d, nn.Conv2d]:
    """The heightmap CNN's three 3x3 convolutions (1 input channel; strides 1, 2, 2; padding 1)."""
    c1, c2, c3 = channels
    return (nn.Conv2d(1, c1, 3, stride=1, padding=1), nn.Conv2d(c1, c2, 3, stride=2, padding=1),
            nn.Conv2d(c2, c3, 3, stride=2, padding=1))


class HeightmapCNN(nn.Module):
    """The placement network's heightmap encoder as a module of its own: H/Sz -> f_h.

    Three 3x3 convolutions with ReLU (strides 1, 2, 2), an adaptive average pool to
    ``pool x pool`` and a linear layer with ReLU. ``CandidateQNet`` runs the same
    computation on layers of its own (``conv1``...``map_fc``, the names its checkpoints hold).

    Args:
        channels: the three convolutions' widths.
        pool: adaptive pool size.
        out_dim: width of f_h.
    """

    def __init__(self, channels: tuple[int, int, int], pool: int, out_dim: int):
        super().__init__()
        self.conv1, self.conv2, self.conv3 = conv_stack(channels)
        self.fc = nn.Linear(channels[2] * pool * pool, out_dim)
        self.pool = pool

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, nx, ny) heightmap / Sz -> f_h (B, out_dim)."""
        return map_features(x, (self.conv1, self.conv2, self.conv3), self.fc, self.pool)[0]
