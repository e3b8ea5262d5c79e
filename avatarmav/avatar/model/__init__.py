"""The avatar model: voxel grids, encodings, the motion-aware field and its occupancy grid (a sibling). Their
settings (ModelConfig, OccupancyConfig) are avatar/config.py's."""

from .field import FAST, REFERENCE, AvatarField, FieldOutput, Kernels
from .occupancy import OccupancyGrid

__all__ = ["FAST", "REFERENCE", "AvatarField", "FieldOutput", "Kernels", "OccupancyGrid"]
