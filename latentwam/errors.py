"""The trainer's error root: every error latentwam raises for a cause the user can fix derives from
``LatentWAMError``, which the ``wam-train`` CLI turns into one line and a non-zero exit."""

from __future__ import annotations


class LatentWAMError(ValueError):
    """Root of latentwam's errors: a ValueError, as most of them are (a bad config, checkpoint, cache or
    batch); a subclass of another kind also derives from the builtin its callers catch (TrainingError is a
    RuntimeError too)."""


class TrainingError(LatentWAMError, RuntimeError):
    """Training cannot start or cannot go on (diverged, too little data, incompatible resume)."""
