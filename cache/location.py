"""Where a cache lives: a local directory or an fsspec URL (``s3://bucket/prefix/navtrain.zarr``, ``gs://...``).

Every file of a store goes through one ``CacheLocation``: the Zarr arrays (``zarr.storage.LocalStore`` for a
directory, ``zarr.storage.FsspecStore`` for a URL) and the files that are not Zarr nodes (Parquet index, done
markers, build report, manifest), so a cache on object storage is as whole as one on disk.

Semantics the writer relies on, per backend:

* **local**: a file is written to a temp file next to it, fsynced and renamed over it (readers and a killed
  process see the old or the whole new file); a new store appears by renaming a complete temp directory.
* **object storage**: an object PUT is atomic (readers see the old or the whole new object). There is no
  rename, so a new store is uploaded with its root ``zarr.json`` last (that key is what "a store exists"
  means) and a creation claim object written with a conditional PUT (If-None-Match) keeps two creators with
  different plans from mixing their files.

Credentials and endpoint come from the usual places: ``storage_options`` given here (``--storage-option
key=value`` on the CLI, e.g. ``endpoint_url=http://127.0.0.1:9000``), fsspec's environment configuration
(``FSSPEC_S3='{"endpoint_url": "..."}'`` or ``FSSPEC_S3_ENDPOINT_URL=...``) and the AWS SDK's own
(``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY``, ``AWS_PROFILE``, instance roles). Storage
options are never written into a cache (they may hold secrets).

A location pickles to its URL and options only (no open file system, no event loop), so it can be sent to
spawn/forkserver DataLoader workers and Ray tasks; each process connects on first use.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping


from cache._io import atomic_write_bytes, crc32c_file
from cache.checksum import crc32c, crc32c_hex
from cache.errors import CacheError, CacheNotFoundError, CacheStorageError, CacheValueError, CacheWriteError

_CRC_BLOCK = 1 << 24  # 16 MiB per streamed read when checksumming a remote object
_LISTING_CACHE_PROTOCOLS = ("s3", "s3a", "gs", "gcs", "az", "abfs", "abfss")


def is_url(path: str | os.PathLike) -> bool:
    """True for ``proto://...`` (other than ``file://``): a store on an fsspec file system."""
    s = os.fspath(path)
    return "://" in s and not s.startswith("file://")


class CacheLocation:
    """A store's root, local or remote, with the few file operations a cache needs (keys are relative,
    ``/``-separated: ``"index/frames.parquet"``, ``"_done/shard_00003.json"``)."""

    def __init__(self, path: str | os.PathLike, storage_options: Mapping[str, Any] | None = None):
        s = os.fspath(path)
        if s.startswith("file://"):
            s = s[len("file://"):]
        self.storage_options = dict(storage_options or {})
        self.is_local = not is_url(s)
        self._path: Path | None = None
        if self.is_local:
            self._path = Path(s)
            self.url = str(self._path)
            self.protocol = "file"
            self.root = str(self._path)
        else:
            self.protocol, _, rest = s.partition("://")
            self.root = rest.rstrip("/")
            if not self.root or self.root.startswith("/"):
                raise CacheValueError("a store URL needs a bucket and a path, e.g. s3://bucket/caches/navtrain.zarr",
                                      path=s)
            self.url = f"{self.protocol}://{self.root}"
        self._fs = None

    # -- identity / pickling ---------------------------------------------------------------------------------
    def __repr__(self) -> str:
        return f"CacheLocation({self.url!r})"

    def __str__(self) -> str:
        return self.url

    def __eq__(self, other: object) -> bool:
        return isinstance(other, CacheLocation) and other.url == self.url

    def __hash__(self) -> int:
        return hash(self.url)

    def __getstate__(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["_fs"] = None  # reconnect in the receiving process (s3fs/aiohttp state is not fork- or pickle-safe)
        return d

    @property
    def path(self) -> Path:
        """The directory of a local store; a remote store has none (use ``key``/``display`` there)."""
        if self._path is None:
            raise AssertionError(f"{self.url} is on object storage and has no local path")
        return self._path

    @property
    def parent_and_name(self) -> tuple[str, str]:
        head, _, name = self.root.rpartition("/")
        return head, name

    @property
    def fs(self):
        """The (synchronous) fsspec file system of a remote store; created on first use in each process."""
        if self.is_local:
            raise AssertionError("local locations use pathlib")
        if self._fs is None:
            import fsspec

            try:
                self._fs = fsspec.filesystem(self.protocol, **self.fs_options())
            except ImportError as exc:
                extra = " (pip install 'latent-wam[s3]')" if self.protocol in ("s3", "s3a") else ""
                raise CacheValueError(f"no file system for {self.protocol}:// URLs is installed{extra}: {exc}",
                                      path=self.url) from None
        return self._fs

    def fs_options(self) -> dict[str, Any]:
        """Options for fsspec: the given ones, with directory-listing caches off by default on object stores:
        markers and objects written by other processes (Ray tasks, array jobs) must be seen at once."""
        opts = dict(self.storage_options)
        if self.protocol in _LISTING_CACHE_PROTOCOLS:
            opts.setdefault("use_listings_cache", False)
        return opts

    def key(self, key: str = "") -> str:
        """Full path of ``key`` on the file system (local: an OS path)."""
        if self.is_local:
            return str(self.path / key) if key else str(self.path)
        return f"{self.root}/{key}" if key else self.root

    def display(self, key: str = "") -> str:
        """``key`` as a user should see it in a message: a local path or a full URL."""
        if self.is_local:
            return self.key(key)
        return f"{self.protocol}://{self.key(key)}"

    def sibling(self, name: str) -> "CacheLocation":
        """A location next to this one (same parent, other name), with the same options."""
        if self.is_local:
            return CacheLocation(self.path.parent / name, self.storage_options)
        head, _ = self.parent_and_name
        return CacheLocation(f"{self.protocol}://{head}/{name}", self.storage_options)

    # -- files ------------------------------------------------------------------------------------------------
    @contextmanager
    def _remote(self, key: str = "", what: str = "request") -> Iterator[None]:
        """Object-store failures other than "not found" (no endpoint, bad credentials, throttling after the
        client's retries) as one CacheError naming the URL."""
        try:
            yield
        except (CacheError, FileNotFoundError, FileExistsError):
            raise
        except PermissionError as exc:
            raise CacheStorageError(f"access denied ({exc}); check the credentials", path=self.display(key)) from None
        except Exception as exc:
            raise CacheStorageError(f"object store {what} failed ({type(exc).__name__}: {exc}); check the endpoint "
                                    "and credentials (--storage-option endpoint_url=..., AWS_ENDPOINT_URL, AWS_*)",
                                    path=self.display(key)) from None

    def _info(self, key: str) -> dict[str, Any] | None:
        with self._remote(key):
            try:
                return self.fs.info(self.key(key))
            except FileNotFoundError:
                return None

    def exists(self, key: str = "") -> bool:
        if self.is_local:
            return (self.path / key).exists()
        return self._info(key) is not None

    def isfile(self, key: str) -> bool:
        if self.is_local:
            return (self.path / key).is_file()
        info = self._info(key)  # (s3fs's own isfile answers False when the endpoint cannot be reached)
        return info is not None and info.get("type") == "file"

    def read_bytes(self, key: str) -> bytes:
        try:
            if self.is_local:
                return (self.path / key).read_bytes()
            with self._remote(key, "read"):
                return self.fs.cat_file(self.key(key))
        except FileNotFoundError:
            raise CacheNotFoundError("file not found", path=self.display(key)) from None

    def read_many(self, keys: Iterable[str]) -> dict[str, bytes | None]:
        """Several small files at once (remote: concurrent GETs); None for a missing one."""
        keys = list(keys)
        if not keys:
            return {}
        if self.is_local:
            out: dict[str, bytes | None] = {}
            for k in keys:
                try:
                    out[k] = (self.path / k).read_bytes()
                except (FileNotFoundError, NotADirectoryError):
                    out[k] = None
            return out
        with self._remote(keys[0], "read"):
            got = self.fs.cat([self.key(k) for k in keys], on_error="return")
        out = {}
        for k in keys:
            v = got.get(self.key(k))
            if isinstance(v, BaseException):
                if not isinstance(v, FileNotFoundError):
                    raise CacheStorageError(f"cannot read ({type(v).__name__}: {v})", path=self.display(k))
                v = None
            out[k] = v
        return out

    def write_bytes(self, key: str, data: bytes | memoryview | list[Any]) -> None:
        """Write ``key`` whole: readers see the old or the whole new content (see the module docstring).
        ``data`` may be a list of buffers, stored back to back (locally without joining them)."""
        try:
            if self.is_local:
                atomic_write_bytes(self.path / key, data)
            else:
                if isinstance(data, bytes):
                    blob = data
                elif isinstance(data, (bytearray, memoryview)):
                    blob = bytes(data)
                else:
                    blob = b"".join(memoryview(b).cast("B") for b in data)
                with self._remote(key, "write"):
                    self.fs.pipe_file(self.key(key), blob)
        except CacheError as exc:
            if isinstance(exc, CacheWriteError) or self.is_local:
                raise
            raise CacheWriteError(str(exc)) from None
        except OSError as exc:
            raise CacheWriteError(f"cannot write ({type(exc).__name__}: {exc})", path=self.display(key)) from exc

    def create_bytes(self, key: str, data: bytes) -> bool:
        """Write ``key`` only if it does not exist (remote: a conditional PUT). False if it already existed."""
        if self.is_local:
            p = self.path / key
            p.parent.mkdir(parents=True, exist_ok=True)
            try:
                with open(p, "xb") as f:
                    f.write(data)
                return True
            except FileExistsError:
                return False
        try:
            with self._remote(key, "write"):
                self.fs.pipe_file(self.key(key), data, mode="create")
            return True
        except FileExistsError:
            return False

    def delete(self, key: str) -> None:
        """Remove a file if it exists."""
        if self.is_local:
            (self.path / key).unlink(missing_ok=True)
            return
        try:
            with self._remote(key, "delete"):
                self.fs.rm_file(self.key(key))
        except FileNotFoundError:
            pass

    def size(self, key: str) -> int:
        if self.is_local:
            return (self.path / key).stat().st_size
        with self._remote(key):
            return int(self.fs.size(self.key(key)))

    def crc32c(self, key: str) -> str:
        """CRC-32C of a stored file as 8 hex digits (remote: streamed, 16 MiB at a time)."""
        if self.is_local:
            return crc32c_file(self.path / key)
        crc = 0
        with self._remote(key, "read"), self.fs.open(self.key(key), "rb", block_size=_CRC_BLOCK) as f:
            while chunk := f.read(_CRC_BLOCK):
                crc = crc32c(chunk, crc)
        return crc32c_hex(crc)

    def list_files(self, prefix: str = "") -> dict[str, int]:
        """Every file under ``prefix`` (recursive): relative key -> size in bytes."""
        if self.is_local:
            top = self.path / prefix if prefix else self.path
            if not top.is_dir():
                return {}
            out: dict[str, int] = {}
            for root, _dirs, files in os.walk(top):
                for f in files:
                    p = Path(root) / f
                    try:
                        out[p.relative_to(self.path).as_posix()] = p.stat().st_size
                    except FileNotFoundError:  # removed while walking (a writer's temp file)
                        pass
            return out
        base = self.key(prefix)
        try:
            with self._remote(prefix, "listing"):
                found = self.fs.find(base, detail=True)
        except FileNotFoundError:
            return {}
        n = len(self.root) + 1
        return {p[n:]: int(info.get("size") or 0) for p, info in found.items() if info.get("type") != "directory"}

    def is_empty(self) -> bool:
        """Nothing stored under the root (a missing directory or prefix is empty)."""
        if self.is_local:
            return not self.path.is_dir() or not any(self.path.iterdir())
        return not self.list_files()

    # -- zarr -------------------------------------------------------------------------------------------------
    def zarr_store(self, read_only: bool):
        """The Zarr store of this location: LocalStore for a directory, FsspecStore (async fsspec) for a URL."""
        if self.is_local:
            from zarr.storage import LocalStore

            return LocalStore(self.path, read_only=read_only)
        from zarr.storage import FsspecStore

        try:
            return FsspecStore.from_url(self.url, storage_options=self.fs_options() or None, read_only=read_only)
        except ImportError as exc:
            raise CacheValueError(f"cannot open {self.protocol}:// stores: {exc}", path=self.url) from None

    # -- checks -----------------------------------------------------------------------------------------------
    def check_writable(self) -> None:
        """Fail at once if nothing can be written here (missing bucket, no permission, bad endpoint)."""
        if self.is_local:
            raise AssertionError("local locations are checked by cache.create")
        import uuid

        bucket = self.root.split("/", 1)[0]
        try:
            with self._remote():
                try:
                    found = self.fs.info(bucket) is not None
                except FileNotFoundError:
                    found = False
            if not found:
                raise CacheWriteError(f"bucket {bucket!r} does not exist (or is not visible with these credentials)",
                                      path=self.url)
            probe = f".wam-cache-write-probe-{uuid.uuid4().hex[:12]}"
            self.fs.pipe_file(self.key(probe), b"")
            self.fs.rm_file(self.key(probe))
        except CacheError:
            raise
        except (OSError, ValueError) as exc:
            raise CacheWriteError(f"output location is not writable ({type(exc).__name__}: {exc})",
                                  path=self.url) from None
        except Exception as exc:
            raise CacheWriteError(f"cannot reach the object store ({type(exc).__name__}: {exc}); check the endpoint "
                                  "and credentials (--storage-option, AWS_ENDPOINT_URL, AWS_*)",
                                  path=self.url) from None


def as_location(path: "str | os.PathLike | CacheLocation", storage_options: Mapping[str, Any] | None = None
                ) -> CacheLocation:
    """``path`` as a CacheLocation (a location is returned as is; ``storage_options`` then must be None)."""
    if isinstance(path, CacheLocation):
        if storage_options and dict(storage_options) != path.storage_options:
            raise ValueError("storage_options given twice (with a CacheLocation and as an argument)")
        return path
    return CacheLocation(path, storage_options)
