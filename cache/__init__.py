"""The Latent-WAM feature cache format: one Zarr v3 group of deduplicated frames plus Parquet indexes.

Imports only wamcore and third-party libraries; ``pipeline`` writes caches, ``latentwam`` reads them. A cache
is a directory or an object-store URL (cache.location).
See docs/design.md ("Cache layout", "Reader") for the layout a plain zarr-python user reads.
"""

from cache import schema
from cache.create import create_store
from cache.errors import CacheError, CacheIncompleteError, CacheNotFoundError
from cache.finalize import finalize
from cache.location import CacheLocation
from cache.plan import CachePlan, FrameStatus
from cache.reader import CacheReader
from cache.shard_writer import CacheWriter
from cache.verify import VerifyReport, verify_cache

__all__ = [
    "schema",
    "CacheReader",
    "CacheLocation",
    "CachePlan",
    "CacheWriter",
    "FrameStatus",
    "create_store",
    "finalize",
    "verify_cache",
    "VerifyReport",
    "CacheError",
    "CacheIncompleteError",
    "CacheNotFoundError",
]
