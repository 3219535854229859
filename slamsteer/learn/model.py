"""The steering network of the paper (DESIGN.md section 3; the supplement's architecture figure).

FEM (feature extraction module): three times [conv 5x5, stride 2, no padding, 30 kernels;
max-pool 2x2, stride 2; ReLU] on a 128x128 RGB image. Sizes at 128x128:
128 -conv-> 62 -pool-> 31 -conv-> 14 -pool-> 7 -conv-> 2 -pool-> 1, so 30 features (30x1x1).

SAP (steering angle prediction): the 30 features concatenated with the 3-way one-hot command
(``slamsteer.labels.command.COMMANDS`` order: left, straight, right) -> FC -> ReLU -> FC -> one
output (``dy`` in metres for the VO and ``gt_labels`` models, steering in radians for the oracle).

FEM and SAP are separate modules: the weather-robust student swaps the FEM and keeps the SAP.
:func:`to_tensor` is the one image-to-tensor transform with the input normalisation; training
and the controller both call it.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from slamsteer.labels.command import COMMANDS
from slamsteer.labels.observe import OBSERVATION_SIZE

#: Kernels of each FEM convolution (the paper's figure).
FEM_CHANNELS = 30
#: Hidden width of the SAP's first FC layer (the paper does not give it).
DEFAULT_SAP_HIDDEN = 64
N_COMMANDS = len(COMMANDS)


def fem_output_side(image_size: int) -> int:
    """Spatial side of the FEM's output for a square input of ``image_size`` pixels."""
    side = image_size
    for _ in range(3):
        side = (side - 5) // 2 + 1  # conv 5x5 stride 2, no padding
        side = side // 2  # max-pool 2x2 stride 2
    return side


def to_tensor(images: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 RGB (B, H, W, 3) (numpy or torch; a memmap slice is fine) -> float32 (B, 3, H, W)
    in channels_last memory layout, scaled to [-1, 1] (x / 127.5 - 1).

    The one input transform of the network: the trainer and the controller both call it, on
    images made by :func:`slamsteer.labels.observe.observation`.
    """
    if isinstance(images, np.ndarray):
        if images.dtype != np.uint8:
            raise ValueError(f"to_tensor: expected uint8 images, got {images.dtype}")
        images = torch.from_numpy(np.ascontiguousarray(images))
    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(
            f"to_tensor: expected uint8 (B, H, W, 3), got {images.dtype} {tuple(images.shape)}"
        )
    # NHWC storage viewed as NCHW is exactly channels_last: no copy until the float conversion
    x = images.permute(0, 3, 1, 2).to(torch.float32)
    return x.mul_(1.0 / 127.5).sub_(1.0)


def one_hot(commands: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(B,) int command indices -> (B, 3) float32 one-hot; ValueError outside 0..2."""
    c = torch.as_tensor(np.asarray(commands), dtype=torch.int64).reshape(-1)
    if len(c) and (int(c.min()) < 0 or int(c.max()) >= N_COMMANDS):
        raise ValueError(f"commands must be indices 0..{N_COMMANDS - 1} of {COMMANDS}")
    return nn.functional.one_hot(c, N_COMMANDS).to(torch.float32)


class FEM(nn.Module):
    """(B, 3, S, S) normalised image -> (B, 30 * side^2) features (side 1 at S = 128)."""

    def __init__(self, image_size: int = OBSERVATION_SIZE, channels: int = FEM_CHANNELS):
        super().__init__()
        if fem_output_side(image_size) < 1:
            raise ValueError(f"image size {image_size} is too small for the FEM")
        self.image_size = image_size
        layers: list[nn.Module] = []
        c_in = 3
        for _ in range(3):
            layers += [
                nn.Conv2d(c_in, channels, kernel_size=5, stride=2, padding=0),
                nn.MaxPool2d(kernel_size=2, stride=2),
                nn.ReLU(inplace=True),
            ]
            c_in = channels
        self.layers = nn.Sequential(*layers)
        self.features = channels * fem_output_side(image_size) ** 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.flatten(self.layers(x), 1)


class SAP(nn.Module):
    """(B, F) features and (B, 3) one-hot command -> (B,) prediction: FC, ReLU, FC."""

    def __init__(self, features: int = FEM_CHANNELS, hidden: int = DEFAULT_SAP_HIDDEN):
        super().__init__()
        self.fc1 = nn.Linear(features + N_COMMANDS, hidden)
        self.fc2 = nn.Linear(hidden, 1)

    def forward(self, features: torch.Tensor, command_one_hot: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.fc1(torch.cat([features, command_one_hot], dim=1)))
        return self.fc2(h).squeeze(1)


class SteeringNet(nn.Module):
    """FEM + SAP: (B, 3, S, S) normalised images and (B, 3) one-hot commands -> (B,)."""

    def __init__(self, image_size: int = OBSERVATION_SIZE, sap_hidden: int = DEFAULT_SAP_HIDDEN):
        super().__init__()
        self.fem = FEM(image_size)
        self.sap = SAP(self.fem.features, sap_hidden)

    @property
    def arch(self) -> dict:
        """What a checkpoint must match to load into this network."""
        return {
            "name": "fem3x30-sap",
            "image_size": self.fem.image_size,
            "features": self.fem.features,
            "sap_hidden": self.sap.fc1.out_features,
        }

    def forward(self, x: torch.Tensor, command_one_hot: torch.Tensor) -> torch.Tensor:
        return self.sap(self.fem(x), command_one_hot)
