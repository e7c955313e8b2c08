"""Opening a cache store and reading its layout; shared by writer, reader, verify and inspect."""

from __future__ import annotations

import itertools
import json
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Literal, TypeVar

import numpy as np
import zarr

from cache import schema
from cache.errors import CacheDamagedError, CacheError, CacheNotFoundError, CacheValueError, CacheVersionError
from cache.location import CacheLocation, as_location

T = TypeVar("T")


def open_root(path: str | Path | CacheLocation, mode: Literal["r", "r+"] = "r") -> zarr.Group:
    """Open the root group of the store at ``path`` (a directory, a URL or a CacheLocation; ``mode`` "r" or
    "r+"), checking format and version. A finished store opens from its consolidated metadata: one read."""
    loc = as_location(path)
    if not loc.isfile("zarr.json"):
        what = "no such directory" if not loc.exists() else "not a Zarr store (no zarr.json)"
        raise CacheNotFoundError(f"no cache here: {what}", path=loc.display())
    with warnings.catch_warnings(), _metadata_errors(loc.display("zarr.json")):
        # index/ and _done/ are not Zarr nodes; zarr warns about them when it lists the group.
        warnings.simplefilter("ignore", category=UserWarning)
        if loc.is_local:
            group = zarr.open_group(str(loc.path), mode=mode)
        else:
            group = zarr.open_group(store=loc.zarr_store(read_only=mode == "r"), mode=mode)
    check_attrs(group.attrs.asdict(), loc.display(), writable=mode == "r+")
    return group


@contextmanager
def _metadata_errors(file: str) -> Iterator[None]:
    """A damaged metadata document (``zarr.json``) as a CacheError naming the file and what is wrong,
    instead of the bare JSON or zarr error that names neither."""
    try:
        yield
    except json.JSONDecodeError as exc:
        raise CacheValueError(f"metadata file is not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno} "
                              "(the store is damaged: restore or rebuild it)", path=file) from None
    except CacheError:
        raise
    except (ValueError, TypeError, KeyError) as exc:
        raise CacheValueError(f"metadata file is not valid Zarr v3 metadata ({type(exc).__name__}: {exc}); the store "
                              "is damaged: restore or rebuild it", path=file) from None


def check_attrs(attrs: dict[str, Any], path: str | Path, *, writable: bool = False) -> None:
    """Raise unless ``attrs`` are a cache's root attributes of a schema version this code reads (``writable``:
    the one it writes; shards of an older layout are never added to, so a store is of one version whole)."""
    missing = [k for k in schema.REQUIRED_ATTRS if k not in attrs]
    if attrs.get(schema.ATTR_FORMAT) != schema.FORMAT_NAME or missing:
        raise CacheValueError(
            f"not a {schema.FORMAT_NAME} store (missing attributes {missing})",
            path=path,
            expected=schema.FORMAT_NAME,
            actual=attrs.get(schema.ATTR_FORMAT),
        )
    version = attrs[schema.ATTR_SCHEMA_VERSION]
    if writable and version != schema.SCHEMA_VERSION and version in schema.READABLE_SCHEMA_VERSIONS:
        raise CacheVersionError(
            "this store has an older cache schema version, which this code reads but does not write; finish "
            "it with the code that started it, or rebuild it into a new --out",
            path=path, expected=schema.SCHEMA_VERSION, actual=version)
    if version not in schema.READABLE_SCHEMA_VERSIONS or isinstance(version, bool):
        raise CacheVersionError(
            "cache schema version is not supported by this code; rebuild the cache or use matching code",
            path=path,
            expected=schema.READABLE_SCHEMA_VERSIONS,
            actual=version,
        )


def schema_version(group: zarr.Group) -> int:
    """The schema version of a store that passed ``check_attrs``."""
    return read_attr(group, schema.ATTR_SCHEMA_VERSION, int)


def read_attr(group: zarr.Group, key: str, kind: type[T]) -> T:
    """Root attribute ``key`` of a store that passed ``check_attrs``, checked to be a ``kind`` (``str``,
    ``dict``, ...): zarr.json is JSON written by a build, and a hand-edited one gets a CacheError, not a
    TypeError further on."""
    value = group.attrs.get(key)
    if not isinstance(value, kind):
        raise CacheValueError(f"root attribute {key!r} has the wrong type", path=str(group.store),
                              expected=kind.__name__, actual=type(value).__name__)
    return value


def read_layout(group: zarr.Group) -> schema.CacheLayout:
    return schema.CacheLayout.from_dict(read_attr(group, schema.ATTR_LAYOUT, dict))


def open_array(group: zarr.Group, name: str, path: str | Path) -> zarr.Array:
    try:
        with _metadata_errors(f"{path}/{name}/zarr.json"):
            arr = group[name]
    except KeyError:
        raise CacheValueError(f"array {name!r} missing from the store", path=path) from None
    if not isinstance(arr, zarr.Array):
        raise CacheValueError(f"{name!r} is not an array", path=path)
    return arr


def chunk_slices(arr: zarr.Array) -> Iterator[tuple[str, tuple[slice, ...]]]:
    """(chunk key, selection) of every chunk of ``arr`` (its outer chunks: shards where it is sharded)."""
    outer = arr.shards or arr.chunks
    grid = [range(-(-n // c)) for n, c in zip(arr.shape, outer)]
    for coords in itertools.product(*grid):
        key = arr.metadata.encode_chunk_key(coords)
        yield key, tuple(slice(i * c, min((i + 1) * c, n)) for i, c, n in zip(coords, outer, arr.shape))


def read_whole(arr: zarr.Array, name: str, path: str | Path) -> np.ndarray:
    """All of ``arr``; a chunk that cannot be read or decoded (flipped bytes fail the codec) is a CacheError
    naming the array and the chunk, instead of the codec's bare error."""
    try:
        return np.asarray(arr[...])
    except Exception:
        bad = damaged_chunks(arr)
        if not bad:
            raise
        key, why = bad[0]
        more = f" (and {len(bad) - 1} more chunks)" if len(bad) > 1 else ""
        err = CacheDamagedError(f"array {name!r}: chunk {name}/{key} cannot be read: {why}{more}", path=path)
        err.array, err.file = name, f"{name}/{key}"
        raise err from None


def damaged_chunks(arr: zarr.Array) -> list[tuple[str, str]]:
    """(chunk key, error) of every chunk of ``arr`` that cannot be read or decoded."""
    bad = []
    for key, sel in chunk_slices(arr):
        try:
            arr[sel]
        except Exception as exc:
            bad.append((key, f"{type(exc).__name__}: {exc}"))
    return bad
