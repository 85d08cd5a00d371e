"""One exception hierarchy. The CLI is the only place that turns these into messages and exit codes."""

from __future__ import annotations

from pathlib import Path


class FruittrackError(Exception):
    """Base class of every error fruittrack raises on purpose (exit code 1 at the CLI)."""


class ConfigError(FruittrackError):
    """A configuration key or value is invalid."""


class InputError(FruittrackError):
    """An input file or folder is missing or not what was expected.

    The message always names the offending path and what was expected of it.
    """

    def __init__(self, path: str | Path, expected: str):
        self.path = Path(path)
        self.expected = expected
        super().__init__(f"{path}: {expected}")


class OutputError(FruittrackError):
    """An output location cannot be written."""


class AlignmentError(FruittrackError):
    """Two sessions cannot be aligned with enough confidence."""


class AmbiguousAlignmentError(AlignmentError):
    """The sessions fit in more than one place (a repetitive row); more of the session may tell them apart."""


class ModelError(FruittrackError):
    """A segmentation model file is unusable (wrong task, unusable input size, ...)."""
