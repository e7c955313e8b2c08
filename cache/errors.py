"""Typed errors of the cache format. All are ``ValueError``s (some also ``FileNotFoundError``) so callers
can catch them with builtins; each carries the path of the store or file and, where it applies, what was
expected and what was found.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


class CacheError(ValueError):
    """Something about a cache on disk is wrong. ``path`` names the store or file."""

    def __init__(
        self,
        message: str,
        *,
        path: str | Path | None = None,
        expected: Any = None,
        actual: Any = None,
    ):
        self.path = str(path) if path is not None else None
        self.expected = expected
        self.actual = actual
        parts = [f"{self.path}: {message}" if self.path else message]
        if expected is not None or actual is not None:
            parts.append(f"(expected {expected!r}, got {actual!r})")
        super().__init__(" ".join(parts))

    def __reduce__(self) -> tuple[Any, ...]:
        # Exactly this error after a pickle round trip (a DataLoader worker sends it to the trainer): the
        # default would call __init__ again with the finished message, prefixing the path a second time.
        return (_rebuild, (type(self), str(self), dict(self.__dict__)))


def _rebuild(cls: type[CacheError], message: str, attrs: dict[str, Any]) -> CacheError:
    base = OSError if issubclass(cls, OSError) else Exception  # OSError's subclasses need OSError's __new__
    err = base.__new__(cls, message)
    base.__init__(err, message)
    err.__dict__.update(attrs)
    return err


class CacheNotFoundError(CacheError, FileNotFoundError):
    """No cache (or no file the cache needs) exists at ``path``."""


class CacheIncompleteError(CacheError):
    """The cache exists but is not finalized (``manifest.json`` missing) or has shards not yet done."""


class CacheVersionError(CacheError):
    """The cache was written with a schema version this code cannot read."""


class CachePlanMismatchError(CacheError):
    """A store already exists at the path but was created from a different plan (other frames, teacher,
    preprocessing or layout); the message names the differing fields."""


class CacheWriteError(CacheError, OSError):
    """The output location cannot be written (permissions, not a directory, disk full)."""


class CacheLayoutError(CacheError):
    """Data handed to the writer does not match the store's layout (shape, dtype, shard range)."""


class CacheNoFeaturesError(CacheError):
    """Teacher features were asked of a cache built without a teacher (``wam-cache build --teacher none``),
    which has none: such a cache serves evaluation and prediction, not training with geometry distillation."""


class SampleNotFoundError(CacheError, LookupError):
    """A sample asked for by index or token is not in the cache: an index out of range or an unknown token.
    ``sample`` is what was asked for; ``closest`` the most similar tokens of the cache (for a token). A
    LookupError but not a KeyError, whose str() would quote the whole message."""

    def __init__(self, message: str, *, path: str | None = None, sample: int | str | None = None,
                 closest: tuple[str, ...] = ()):
        super().__init__(message, path=path)
        self.sample = sample
        self.closest = closest


class CacheDamagedError(CacheError):
    """Stored bytes of a finished cache are damaged or gone: a chunk whose CRC-32C does not match, a shard
    object that is missing or has no chunk for a frame. ``path`` is the store; ``array``, ``shard``, ``frame``
    and ``file`` (the object's key in the store) say where; ``expected``/``actual`` the checksums or sizes.
    Every argument but the message has a default, so the error survives being re-raised from a DataLoader
    worker (which rebuilds it from its message alone)."""

    def __init__(self, message: str, *, path: str | Path | None = None, array: str | None = None,
                 shard: int | None = None, frame: int | None = None, file: str | None = None,
                 expected: Any = None, actual: Any = None):
        self.array, self.shard, self.frame, self.file = array, shard, frame, file
        where = [f"array {array!r}" if array else "", f"shard {shard}" if shard is not None else "",
                 f"frame {frame}" if frame is not None else "", f"({file})" if file else ""]
        head = " ".join(w for w in where if w)
        super().__init__(f"damaged cache: {head + ': ' if head else ''}{message}; restore the store or rebuild it",
                         path=path, expected=expected, actual=actual)
