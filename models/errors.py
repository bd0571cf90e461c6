"""One exception root for the learning package."""

from __future__ import annotations


class ModelError(Exception):
    """Root of every error models/ raises."""


class DataError(ModelError, ValueError):
    """Training data that cannot be used as given."""


class ArtifactError(ModelError):
    """A model file that is missing, of another format version, or tampered with."""


class ActivationError(ModelError):
    """A model that may not drive the robot under the current controller."""
