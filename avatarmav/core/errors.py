"""Errors a user can cause and fix. The CLI prints them as one line, without a traceback."""


class AvatarMavError(Exception):
    """Base class of every error caused by input the user gave (files, arguments) or by the machine it runs on."""


class DatasetError(AvatarMavError):
    """A tracked dataset is missing, unreadable or inconsistent."""


class RunError(AvatarMavError):
    """A run folder is missing, incomplete or incompatible with the requested action."""


class VideoError(AvatarMavError):
    """A video cannot be opened or decoded, or holds no usable frames."""


class PreprocessError(AvatarMavError):
    """A video cannot be turned into a tracked dataset (no face, too few usable frames, ...)."""


class ConfigError(AvatarMavError, ValueError):
    """A setting, given on the command line or read from a file, has the wrong type or is out of its range."""


class OutputError(AvatarMavError):
    """An output cannot be written where asked: not writable, or a folder avatarmav may not replace."""


class ResourceError(AvatarMavError):
    """The machine lacks the memory or the disk space a setting needs."""
