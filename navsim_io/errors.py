"""Typed errors of the NAVSIM / OpenScene input (data root, log pickles, frames, camera images).

Every error is a ``ValueError`` (so a CLI turns it into one line and a non-zero exit) and carries the file and,
where there is one, the frame token, so a reader can report exactly which input is bad and a caller can tell
the cases apart by type:

* ``DataRootError``  the OpenSCENE data root (or a folder inside it) is missing
* ``LogReadError``   a log pickle that is truncated, unreadable or not a list of frame dicts
* ``DuplicateTokenError`` two log entries with one token (a ``LogReadError``; names both)
* ``FrameError``     a frame that lacks a configured camera or a key, has a non-finite pose or
                     calibration, or a K that is not 3x3
* ``MissingCameraError`` a frame without a configured camera (a ``FrameError``)
* ``ImagePathError`` a camera ``data_path`` that points outside the sensor root (a ``FrameError``)
* ``ImageError``     a camera image that is missing, unreadable, corrupt or of the wrong size
"""

from __future__ import annotations

from pathlib import Path

from wamcore.errors import LocatedInputError


class NavsimInputError(LocatedInputError):
    """Base of the NAVSIM input errors. ``path`` and ``token`` say where; the message says what."""


class DataRootError(NavsimInputError):
    """The data root (``--data-root`` / ``$OPENSCENE_DATA_ROOT``) or a folder inside it does not exist."""


class LogReadError(NavsimInputError):
    """A ``navsim_logs`` pickle cannot be read (truncated, unreadable, not a list of frame dicts)."""


class FrameError(NavsimInputError):
    """One frame dict of a log is unusable; ``camera`` names the camera when the problem is one."""

    def __init__(
        self,
        message: str,
        *,
        path: str | Path | None = None,
        token: str | None = None,
        camera: str | None = None,
    ):
        if camera is not None:
            message = f"camera {camera}: {message}"
        super().__init__(message, path=path, token=token)
        self.camera = camera


class MissingCameraError(FrameError):
    """A frame lacks a configured camera (or its ``cams`` entry is not a dict of cameras)."""


class ImagePathError(FrameError):
    """A camera's ``data_path`` is absolute or climbs out of the sensor root with ``..``: never read."""


class DuplicateTokenError(LogReadError):
    """Two log entries carry the same token: a token must name one frame. ``path``/``index`` are the first
    entry, ``other_path``/``other_index`` the second (the same file for a duplicate inside one log)."""

    def __init__(self, token: str, *, path: str | Path, index: int, other_path: str | Path, other_index: int):
        where = (f"entries {index} and {other_index} of this log" if str(path) == str(other_path)
                 else f"entry {index} of this log and entry {other_index} of {other_path}")
        super().__init__(f"token {token} is used twice, by {where}; a token must name one frame", path=path)
        self.token = token
        self.index = index
        self.other_path = str(other_path)
        self.other_index = other_index
        self.expected = "unique frame tokens"
        self.actual = f"{path}[{index}], {other_path}[{other_index}]"


class ImageError(NavsimInputError):
    """A camera image is missing, cannot be decoded (corrupt data included), or has an unexpected size."""
