"""The avatar model: voxel grids, encodings, the motion-aware field and its occupancy grid (a sibling)."""

from .field import FAST, MOTION_KINDS, PRECISIONS, REFERENCE, AvatarField, FieldOutput, Kernels, ModelConfig
from .occupancy import OccupancyConfig, OccupancyGrid

__all__ = ["FAST", "MOTION_KINDS", "PRECISIONS", "REFERENCE", "AvatarField", "FieldOutput", "Kernels", "ModelConfig",
           "OccupancyConfig", "OccupancyGrid"]
