"""The project's exception types: each names the file (and line, for text formats) and the problem."""

from __future__ import annotations

import os


class GestureError(Exception):
    """Base class of every error the project raises on purpose."""


class InputFileError(GestureError):
    """A user-supplied file is unreadable or malformed."""

    def __init__(self, path, reason: str, line: int | None = None):
        self.path = os.fspath(path) if path is not None else "<memory>"
        self.reason = reason
        self.line = line
        where = f"{self.path}, line {line}" if line is not None else self.path
        super().__init__(f"{where}: {reason}")


class BVHError(InputFileError):
    """A BVH file that cannot be parsed (empty, truncated, wrong row length, NaN, ...)."""


class AudioError(InputFileError):
    """An audio file that cannot be used as speech input."""


class SkeletonError(GestureError):
    """A skeleton that does not match what the caller needs (e.g. not the 75-joint ZeroEGGS rig)."""


class CheckpointError(InputFileError):
    """A checkpoint that is missing, incomplete or of an unknown format version."""


class ConfigError(GestureError):
    """A configuration key or value that does not exist or is out of range."""


class DatasetError(InputFileError):
    """A dataset folder with missing, unmatched or inconsistent files."""


class Cancelled(GestureError):
    """Raised inside generation when the caller's cancel check returns True."""
