"""Typed errors of the Latent-WAM model: a batch that does not match the model's config."""

from __future__ import annotations

from latentwam.errors import LatentWAMError


class ModelInputError(LatentWAMError):
    """A batch does not fit the model: names the batch key, what was expected, what was given and the fix."""

    def __init__(self, key: str, expected: str, actual: str, fix: str | None = None):
        msg = f"batch[{key!r}]: expected {expected}, got {actual}"
        if fix:
            msg += f" ({fix})"
        super().__init__(msg)
        self.key = key
        self.expected = expected
        self.actual = actual
