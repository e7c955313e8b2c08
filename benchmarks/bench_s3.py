"""Benchmark: cache read throughput from object storage (a local S3 server) vs local disk, in one run.

The cache is built by the real build path (synthetic world, tiny teacher at the real feature size: 3 views x
512 patches x 2048 fp16 per frame), uploaded to an S3-compatible server started here on 127.0.0.1 (moto's
server mode, a real HTTP endpoint), and read back with ``cache.reader.CacheReader`` in random training batches:

* ``local, warm``: the store on local disk, in the page cache;
* ``local, cold``: the same after evicting its files from the page cache (posix_fadvise DONTNEED);
* ``s3, ranged``: the s3:// URL with the reader's coalesced reads (one ranged GET per run of frames and shard,
  a batch's GETs issued at once; cache.frame_reads.FrameRangeReader);
* ``s3, zarr slicing``: the same URL through zarr's own FsspecStore slicing (index + one GET per frame);
* the same local and s3 (ranged) through a DataLoader with spawn workers (the trainer's setting).

Also timed: uploading the store, and staging it back to local disk (fsspec copy) + ``verify`` of the copy, as
docs/scale_out.md recommends before training. Reported: samples/s and MB/s of delivered tensors, HTTP GETs per
batch (counted on the client), and the ratios s3/local measured in the same run.

    .venv/bin/python benchmarks/bench_s3.py [--logs 2] [--frames-per-log 40] [--feature-dim 2048]
                                            [--batch 8] [--batches 16] [--workers 2] [--json out.json]

moto is a single Python process sharing this machine's CPUs with the reader, so the s3 numbers are a
lower bound for a real object store with a fast network; the request counts do not depend on the server.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _common import build_demo_cache, describe_machine, evict
from cache.location import CacheLocation
from cache.reader import CacheReader
from cache.verify import verify_cache

KEY = SECRET = "bench"


def machine() -> str:
    return describe_machine(("zarr", "s3fs", "moto"))


def _die_with_parent() -> None:
    """In the server's process: end with the process that started it, even if that one is killed (Linux)."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def start_moto() -> tuple[subprocess.Popen, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = tempfile.TemporaryFile()  # a line per request: never into an undrained pipe
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=log, preexec_fn=_die_with_parent)
    url = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            urllib.request.urlopen(f"{url}/moto-api/", timeout=1)
            return proc, url
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError("moto server did not start")


def build_cache(work: Path, logs: int, frames_per_log: int, feature_dim: int) -> Path:
    return build_demo_cache(work, logs, frames_per_log, feature_dim, image_size=(960, 540))


class GetCounter:
    """HTTP GetObject requests sent by the reader's S3 clients (botocore's event hooks: the real requests)."""

    def __init__(self):
        self.n = 0
        self.hooked: set[int] = set()

    def hook(self, reader: CacheReader) -> None:
        clients = [reader.location.fs.s3, getattr(reader.group.store.fs, "_s3", None)]
        for c in clients:
            if c is not None and id(c) not in self.hooked:
                c.meta.events.register("before-send.s3.GetObject", self._count)
                self.hooked.add(id(c))

    def _count(self, request, **kwargs):
        self.n += 1


def time_reader(reader: CacheReader, batches: list[np.ndarray], counter: GetCounter | None = None) -> dict:
    reader.get_batch(batches[0])  # open, load the small arrays, warm the connection pool / shard indexes
    if counter is not None:
        counter.hook(reader)
        counter.n = 0
    nbytes, t0 = 0, time.perf_counter()
    for idx in batches[1:]:
        b = reader.get_batch(idx)
        nbytes += b["images"].nbytes + b["features"].nbytes
    dt = time.perf_counter() - t0
    n = len(batches) - 1
    out = {"samples_per_s": n * len(batches[0]) / dt, "MB_per_s": nbytes / dt / 1e6, "s_per_batch": dt / n}
    if counter is not None:
        out["gets_per_batch"] = counter.n / n
    return out


class _Samples:
    def __init__(self, reader):
        self.reader = reader

    def __len__(self):
        return len(self.reader)

    def __getitems__(self, items):
        return self.reader.get_batch(items)


def _to_tensors(batch):
    # As the trainer's collate: tensors (zero-copy from numpy) travel from the workers through shared memory.
    import torch

    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


def time_loader(reader: CacheReader, batches: list[np.ndarray], workers: int) -> dict:
    from torch.utils.data import DataLoader

    loader = DataLoader(_Samples(reader), batch_sampler=[b.tolist() for b in batches], num_workers=workers,
                        multiprocessing_context="spawn", collate_fn=_to_tensors, prefetch_factor=2)
    it = iter(loader)
    next(it)  # worker start-up excluded
    nbytes, t0 = 0, time.perf_counter()
    for b in it:
        nbytes += b["images"].nbytes + b["features"].nbytes
    dt = time.perf_counter() - t0
    n = len(batches) - 1
    return {"samples_per_s": n * len(batches[0]) / dt, "MB_per_s": nbytes / dt / 1e6, "s_per_batch": dt / n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--logs", type=int, default=2)
    ap.add_argument("--frames-per-log", type=int, default=40)
    ap.add_argument("--feature-dim", type=int, default=2048)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--batches", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers for the loader rows (0: skip them)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    info = {"machine": machine(), "date": time.strftime("%Y-%m-%d")}
    proc, endpoint = start_moto()
    opts = {"endpoint_url": endpoint, "key": KEY, "secret": SECRET}
    # The loader's spawn workers get only the URL: endpoint and credentials from the standard environment.
    os.environ.update(AWS_ENDPOINT_URL=endpoint, AWS_ACCESS_KEY_ID=KEY, AWS_SECRET_ACCESS_KEY=SECRET,
                      AWS_DEFAULT_REGION="us-east-1")
    url = "s3://bench/cache.zarr"
    try:
        with tempfile.TemporaryDirectory(prefix="bench-s3-") as d:
            work = Path(d)
            t0 = time.perf_counter()
            local = build_cache(work, args.logs, args.frames_per_log, args.feature_dim)
            info["build_s"] = time.perf_counter() - t0
            info["store"] = upload_and_stage(local, url, opts, work)
            rows = time_read_paths(local, url, opts, args)
            info["rows"] = rows
            per_sample = next(iter(rows.values()))["MB_per_s"] / next(iter(rows.values()))["samples_per_s"]
            info["MB_per_sample"] = per_sample
    finally:
        proc.terminate()
        proc.wait()
    info["ratios"] = read_path_ratios(rows, args.workers)
    print_report(info, args)
    if args.json:
        args.json.write_text(json.dumps(info, indent=1))


def upload_and_stage(local: Path, url: str, opts: dict, work: Path) -> dict:
    """Upload the store, stage it back to local disk and verify the staged copy: sizes and rates."""
    size = sum(p.stat().st_size for p in local.rglob("*") if p.is_file())
    fs = CacheLocation(url, opts).fs
    fs.mkdir("bench")
    t0 = time.perf_counter()
    fs.put(str(local) + "/", "bench/cache.zarr", recursive=True)
    up = time.perf_counter() - t0
    t0 = time.perf_counter()
    staged = work / "staged.zarr"
    fs.get("bench/cache.zarr/", str(staged), recursive=True)
    down = time.perf_counter() - t0
    t0 = time.perf_counter()
    ok = verify_cache(staged).ok
    ver = time.perf_counter() - t0
    assert ok, "the staged copy does not verify"
    return {"bytes": size, "samples": len(CacheReader(local)), "shards": CacheReader(local).layout.num_shards,
            "upload_MB_per_s": size / up / 1e6, "stage_MB_per_s": size / down / 1e6,
            "stage_s": down, "verify_staged_s": ver}


def time_read_paths(local: Path, url: str, opts: dict, args) -> dict[str, dict]:
    """The same random batches through every read path: local warm and cold, S3 ranged and zarr slicing, and
    (with ``args.workers``) DataLoaders over local and S3."""
    n = len(CacheReader(local))
    rng = np.random.default_rng(0)
    batches = [np.sort(rng.choice(n, args.batch, replace=False)) for _ in range(args.batches + 1)]
    rows = {}
    rows["local, warm"] = time_reader(CacheReader(local), batches)
    evict(local)
    cold = CacheReader(local)
    cold.get_batch(batches[0])
    evict(local)
    rows["local, cold"] = time_reader_cold(cold, batches, local)
    rows["s3, ranged"] = time_reader(CacheReader(url, storage_options=opts), batches, GetCounter())
    rows["s3, zarr slicing"] = time_reader(CacheReader(url, storage_options=opts, ranged_reads=False), batches,
                                           GetCounter())
    if args.workers:
        rows[f"local, DataLoader {args.workers} spawn workers"] = time_loader(CacheReader(local), batches,
                                                                               args.workers)
        rows[f"s3, ranged, DataLoader {args.workers} spawn workers"] = time_loader(CacheReader(url), batches,
                                                                                    args.workers)
    return rows


def read_path_ratios(rows: dict[str, dict], workers: int) -> dict[str, float]:
    def ratio(a: str, b: str) -> float:
        return rows[a]["samples_per_s"] / rows[b]["samples_per_s"]

    ratios = {"s3 ranged / local warm": ratio("s3, ranged", "local, warm"),
              "s3 ranged / local cold": ratio("s3, ranged", "local, cold"),
              "s3 ranged / s3 zarr slicing": ratio("s3, ranged", "s3, zarr slicing")}
    if workers:
        ratios["s3 / local, DataLoader"] = ratio(f"s3, ranged, DataLoader {workers} spawn workers",
                                                 f"local, DataLoader {workers} spawn workers")
    return ratios


def print_report(info: dict, args) -> None:
    st, rows = info["store"], info["rows"]
    print(f"machine: {info['machine']}")
    print(f"store: {st['bytes'] / 1e9:.2f} GB, {st['samples']} samples, {st['shards']} shards, "
          f"{info['MB_per_sample']:.1f} MB of tensors per sample; upload {st['upload_MB_per_s']:.0f} MB/s, "
          f"stage to local disk {st['stage_MB_per_s']:.0f} MB/s ({st['stage_s']:.1f} s) "
          f"+ verify {st['verify_staged_s']:.1f} s")
    print(f"\n| read path (batch {args.batch}, {args.batches} batches) | samples/s | MB/s | s/batch | GETs/batch |")
    print("|---|---|---|---|---|")
    for name, r in rows.items():
        gets = f"{r['gets_per_batch']:.1f}" if "gets_per_batch" in r else "-"
        print(f"| {name} | {r['samples_per_s']:.1f} | {r['MB_per_s']:.0f} | {r['s_per_batch']:.3f} | {gets} |")
    print()
    for k, v in info["ratios"].items():
        print(f"ratio {k}: {v:.2f}")


def time_reader_cold(reader: CacheReader, batches: list[np.ndarray], store: Path) -> dict:
    """Like time_reader, the store evicted from the page cache before every batch."""
    nbytes, dt = 0, 0.0
    for idx in batches[1:]:
        evict(store)
        t0 = time.perf_counter()
        b = reader.get_batch(idx)
        dt += time.perf_counter() - t0
        nbytes += b["images"].nbytes + b["features"].nbytes
    n = len(batches) - 1
    return {"samples_per_s": n * len(batches[0]) / dt, "MB_per_s": nbytes / dt / 1e6, "s_per_batch": dt / n}


if __name__ == "__main__":
    main()
