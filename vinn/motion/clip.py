"""A clip: the type every part of the project passes motion in (read from BVH, written to
BVH, glTF and USD, made by the controller)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .skeleton import Skeleton, forward_kinematics


@dataclass
class Motion:
    """Local joint rotations (F, J, 4) and translations (F, J, 3), float64."""

    skeleton: Skeleton
    rotations: torch.Tensor
    positions: torch.Tensor
    frame_time: float
    rotation_order: str = "ZXY"
    name: str = ""
    # the CHANNELS to write each joint with (a client's rig keeps its own layout); None:
    # the writer's default, 6 on the root and 3 rotations on every other joint
    channels: tuple[tuple[str, ...], ...] | None = None
    file_channels: tuple[tuple[str, ...], ...] | None = None  # as the file read had them
    # (F, C) foot contacts in [0, 1] where the motion's maker knows them (the network's, in
    # its foot joints' order): a rig's toes are held by them; a file read has none
    contacts: np.ndarray | None = None

    @property
    def frames(self) -> int:
        return self.rotations.shape[0]

    def global_positions(self) -> torch.Tensor:
        return forward_kinematics(self.skeleton.parents, self.rotations, self.positions)[1]
