"""Typed errors of the cache format, all rooted in ``CacheError`` (what the CLIs catch); each carries the
path of the store or file and, where it applies, what was expected and what was found. Each kind is also a
builtin, so callers can tell a bad value from a bad disk with builtins too:

* ``CacheValueError`` (a ``ValueError``): what a store holds, or what was asked of it, does not fit the
  format: an unfinished or foreign store, another schema version or plan, bad metadata, an unknown sample
  (``SampleNotFoundError``, also a ``LookupError``), no cache at the path (``CacheNotFoundError``, also a
  ``FileNotFoundError``);
* ``CacheStorageError`` (an ``OSError``, not a ``ValueError``): the storage fails: stored bytes that are
  damaged or gone (``CacheDamagedError``), a location that cannot be written (``CacheWriteError``), an
  object store that refuses or fails a request.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


class CacheError(Exception):
    """Something about a cache is wrong; the root of the cache's errors. ``path`` names the store or file.
    Raise one of its kinds (CacheValueError, CacheStorageError or a subclass), which are builtins too."""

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


class CacheValueError(CacheError, ValueError):
    """A store's contents, or what was asked of it, do not fit the cache format (bad metadata or tables,
    a wrong attribute, a URL without a bucket). A ValueError."""


class CacheStorageError(CacheError, OSError):
    """The storage fails: stored bytes damaged or gone, a location that cannot be written, an object store
    that refuses or fails a request. An OSError and not a ValueError: the data asked for is fine, the disk
    or the service is not."""


class CacheNotFoundError(CacheValueError, FileNotFoundError):
    """No cache (or no file the cache needs) exists at ``path`` (a FileNotFoundError)."""


class CacheIncompleteError(CacheValueError):
    """The cache exists but is not finalized (``manifest.json`` missing) or has shards not yet done."""


class CacheVersionError(CacheValueError):
    """The cache was written with a schema version this code cannot read."""


class CachePlanMismatchError(CacheValueError):
    """A store already exists at the path but was created from a different plan (other frames, teacher,
    preprocessing or layout); the message names the differing fields."""


class CacheWriteError(CacheStorageError):
    """The output location cannot be written (permissions, not a directory, disk full)."""


class CacheLayoutError(CacheValueError):
    """Data handed to the writer does not match the store's layout (shape, dtype, shard range)."""


class CachePreprocessError(CacheValueError):
    """The resize + centre crop of a cache's images (``cache.preprocess``) cannot be applied: a preprocessing
    record (a cache's ``preprocess`` attribute, or the one a checkpoint kept of its training cache) that does
    not describe a resize and crop, or an image that is not a (H, W, 3) uint8 array of the source size."""


class CacheNoFeaturesError(CacheValueError):
    """Teacher features were asked of a cache built without a teacher (``wam-cache build --teacher none``),
    which has none: such a cache serves evaluation and prediction, not training with geometry distillation."""


class SampleNotFoundError(CacheValueError, LookupError):
    """A sample asked for by index or token is not in the cache: an index out of range or an unknown token.
    ``sample`` is what was asked for; ``closest`` the most similar tokens of the cache (for a token). A
    LookupError but not a KeyError, whose str() would quote the whole message."""

    def __init__(self, message: str, *, path: str | None = None, sample: int | str | None = None,
                 closest: tuple[str, ...] = ()):
        super().__init__(message, path=path)
        self.sample = sample
        self.closest = closest


class CacheDamagedError(CacheStorageError):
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
