"""The avatar model: voxel grids, encodings, the motion-aware field, its MLPs and named kernels, and its occupancy
grid (a sibling). Their settings (ModelConfig, OccupancyConfig) are avatar/config.py's."""

from .field import AvatarField, FieldOutput
from .kernels import FAST, REFERENCE, Kernels
from .occupancy import OccupancyGrid

__all__ = ["FAST", "REFERENCE", "AvatarField", "FieldOutput", "Kernels", "OccupancyGrid"]
