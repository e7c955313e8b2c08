"""Opening a cache store and reading its layout; shared by writer, reader, verify and inspect."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Literal, TypeVar

import zarr

from cache import schema
from cache.errors import CacheError, CacheNotFoundError, CacheVersionError
from cache.location import CacheLocation, as_location

T = TypeVar("T")


def open_root(path: str | Path | CacheLocation, mode: Literal["r", "r+"] = "r") -> zarr.Group:
    """Open the root group of the store at ``path`` (a directory, a URL or a CacheLocation; ``mode`` "r" or
    "r+"), checking format and version. A finished store opens from its consolidated metadata: one read."""
    loc = as_location(path)
    if not loc.isfile("zarr.json"):
        what = "no such directory" if not loc.exists() else "not a Zarr store (no zarr.json)"
        raise CacheNotFoundError(f"no cache here: {what}", path=loc.display())
    with warnings.catch_warnings():
        # index/ and _done/ are not Zarr nodes; zarr warns about them when it lists the group.
        warnings.simplefilter("ignore", category=UserWarning)
        if loc.is_local:
            group = zarr.open_group(str(loc.path), mode=mode)
        else:
            group = zarr.open_group(store=loc.zarr_store(read_only=mode == "r"), mode=mode)
    check_attrs(group.attrs.asdict(), loc.display())
    return group


def check_attrs(attrs: dict[str, Any], path: str | Path) -> None:
    missing = [k for k in schema.REQUIRED_ATTRS if k not in attrs]
    if attrs.get(schema.ATTR_FORMAT) != schema.FORMAT_NAME or missing:
        raise CacheError(
            f"not a {schema.FORMAT_NAME} store (missing attributes {missing})",
            path=path,
            expected=schema.FORMAT_NAME,
            actual=attrs.get(schema.ATTR_FORMAT),
        )
    if attrs[schema.ATTR_SCHEMA_VERSION] != schema.SCHEMA_VERSION:
        raise CacheVersionError(
            "cache schema version is not supported by this code; rebuild the cache or use matching code",
            path=path,
            expected=schema.SCHEMA_VERSION,
            actual=attrs[schema.ATTR_SCHEMA_VERSION],
        )


def read_attr(group: zarr.Group, key: str, kind: type[T]) -> T:
    """Root attribute ``key`` of a store that passed ``check_attrs``, checked to be a ``kind`` (``str``,
    ``dict``, ...): zarr.json is JSON written by a build, and a hand-edited one gets a CacheError, not a
    TypeError further on."""
    value = group.attrs.get(key)
    if not isinstance(value, kind):
        raise CacheError(f"root attribute {key!r} has the wrong type", path=str(group.store),
                         expected=kind.__name__, actual=type(value).__name__)
    return value


def read_layout(group: zarr.Group) -> schema.CacheLayout:
    return schema.CacheLayout.from_dict(read_attr(group, schema.ATTR_LAYOUT, dict))


def open_array(group: zarr.Group, name: str, path: str | Path) -> zarr.Array:
    try:
        arr = group[name]
    except KeyError:
        raise CacheError(f"array {name!r} missing from the store", path=path) from None
    if not isinstance(arr, zarr.Array):
        raise CacheError(f"{name!r} is not an array", path=path)
    return arr
