"""The avatar model: voxel grids, encodings and the motion-aware field."""

from .field import MOTION_KINDS, PRECISIONS, AvatarField, FieldOutput, ModelConfig

__all__ = ["MOTION_KINDS", "PRECISIONS", "AvatarField", "FieldOutput", "ModelConfig"]
