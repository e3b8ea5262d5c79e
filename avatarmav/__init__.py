"""avatarmav: fast 3D head avatars from a monocular portrait video (AvatarMAV, SIGGRAPH 2023)."""

__version__ = "0.1.0"
