"""The shape of an input error both input readers share (navsim_io, pipeline): a message with where it
happened (a file and/or a NAVSIM token) in front, and the parts kept as attributes for a caller."""

from __future__ import annotations

from pathlib import Path


class LocatedInputError(ValueError):
    """``"<path>, token <token>: <message>"``; ``path`` and ``token`` say where, ``detail`` what."""

    def __init__(self, message: str, *, path: str | Path | None = None, token: str | None = None):
        parts = []
        if path is not None:
            parts.append(str(path))
        if token is not None:
            parts.append(f"token {token}")
        where = ", ".join(parts) + ": " if parts else ""
        super().__init__(f"{where}{message}")
        self.path = str(path) if path is not None else None
        self.token = token
        self.detail = message

    def __reduce__(self):
        # Raised in a worker process (the split's scan, planning, decoding) and pickled back to the parent: rebuilt
        # as it was (message and attributes) without calling __init__, whose signature differs between subclasses.
        return _rebuild, (type(self), self.args, self.__dict__)


def _rebuild(cls: type[LocatedInputError], args: tuple, state: dict) -> LocatedInputError:
    err = cls.__new__(cls)
    err.args = args
    err.__dict__.update(state)
    return err
