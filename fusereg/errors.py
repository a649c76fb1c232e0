"""Errors raised at fusereg's public boundaries. Each message names the file or key and the problem."""

__all__ = ["FuseregError", "ShapeError", "LandmarkError", "CheckpointError", "ConfigError", "OutputError", "FAILED_EXIT_CODE"]

#: Exit code of a command whose result was made but judged implausible (a wrong map or fit).
FAILED_EXIT_CODE = 3


class FuseregError(ValueError):
    """Base class: bad input a user can fix."""


class ShapeError(FuseregError):
    """A mesh or point cloud that cannot be used (empty, NaN, unreadable, degenerate)."""


class LandmarkError(FuseregError):
    """Missing, out-of-range or inconsistent landmarks."""


class CheckpointError(FuseregError):
    """A saved flow that is truncated, corrupt or of the wrong kind."""


class ConfigError(FuseregError):
    """A configuration value that is unknown, of the wrong type or out of range."""


class OutputError(FuseregError, OSError):
    """An output that cannot be written (a read-only or full disk), named by the user's path; an
    OSError too, for callers that catch those around writes."""
