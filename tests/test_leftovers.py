"""Nothing outlives a killed process: after SIGKILL of `wam-cache build` or `wam-train run` no worker process
(decode pool, DataLoader workers, the forkserver they come from) remains; the temp files of writes a killed
process never finished (shard objects, done markers, the frame table, the build report, the manifest, a
checkpoint) are removed on resume, by finalize and when checkpoints rotate, while a live writer's are kept.

Real builds and training runs as processes; the leftovers are real files named as the writers name them,
left by a process that really ended.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from _trainer_cache import ensure_trainer_cache
from cache import schema
from wamcore import faults
from latentwam.checkpoint import list_checkpoints

REPO = Path(__file__).resolve().parents[1]
CACHE_CLI = "from pipeline.cli import main; main(prog_name='wam-cache')"
TRAIN_CLI = "from latentwam.cli import main; main(prog_name='wam-train')"
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and prctl are Linux's")


def _cli(program: str, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", program, *map(str, args)], capture_output=True, text=True,
                          timeout=600, cwd=REPO)


# ---- processes ----------------------------------------------------------------------------------------------


def _stat(pid: int) -> tuple[int, str, int] | None:
    """(parent pid, state, start time in clock ticks) of a process, None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[1]), fields[0], int(fields[19])


def _descendants(root: int) -> dict[int, int]:
    """pid -> start time of every living descendant of ``root`` (a /proc scan)."""
    stats = {int(d): _stat(int(d)) for d in os.listdir("/proc") if d.isdigit()}
    children: dict[int, list[int]] = {}
    for pid, st in stats.items():
        if st is not None:
            children.setdefault(st[0], []).append(pid)
    found, todo = {}, [root]
    while todo:
        for child in children.get(todo.pop(), []):
            st = stats[child]
            if st is not None and st[1] not in "ZX":
                found[child] = st[2]
                todo.append(child)
    return found


def _survivors(procs: dict[int, int]) -> list[int]:
    """The processes of ``procs`` (pid -> start time) still running (not the same pid reused, not zombies)."""
    alive = []
    for pid, start in procs.items():
        st = _stat(pid)
        if st is not None and st[2] == start and st[1] not in "ZX":
            alive.append(pid)
    return alive


def _kill_and_check_nothing_survives(proc: subprocess.Popen, ready, what: str, min_children: int) -> None:
    """Wait until ``ready()`` and ``min_children`` descendants exist, SIGKILL ``proc`` alone, and assert
    every one of its descendants is gone within 10 s (killing any that are not, so no test leaves orphans)."""
    end = time.monotonic() + 300
    kids: dict[int, int] = {}
    while time.monotonic() < end:
        kids = _descendants(proc.pid)
        if ready() and len(kids) >= min_children:
            break
        if proc.poll() is not None:
            pytest.fail(f"{what} ended (exit {proc.returncode}) first: {proc.communicate()[1][-2000:]}")
        time.sleep(0.1)
    else:
        proc.kill()
        pytest.fail(f"{what}: not ready within 300 s ({len(kids)} children)")
    kids = _descendants(proc.pid)  # the complete set, right before the kill
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    end = time.monotonic() + 10
    while _survivors(kids) and time.monotonic() < end:
        time.sleep(0.1)
    left = _survivors(kids)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"{len(left)} of the {len(kids)} processes of {what} outlived it by 10 s: {left}"


@pytest.mark.slow
@linux_only
def test_sigkill_of_a_build_leaves_no_decode_worker_or_forkserver(demo_dataset, tmp_path):
    ds = demo_dataset
    out = tmp_path / "c.zarr"
    w, h = ds.image_size
    # The build stops itself after its first done marker (wamcore.faults), its decode workers alive: the
    # SIGKILL below lands mid-build, however fast the machine.
    proc = subprocess.Popen(
        [sys.executable, "-c", CACHE_CLI, "build", "--split", ds.train_split, "--data-root", str(ds.root),
         "--devkit-root", str(ds.devkit_root), "--out", str(out), "--teacher", "tiny", "--teacher-option",
         "feature_dim=16", "--frames-per-shard", "4", "--workers", "2", "--source-size", f"{w}x{h}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=REPO,
        env={**os.environ, faults.ENV_VAR: "after_rename:*/_done/shard_*.json@1=stop"})
    done_dir = out / schema.DONE_DIR
    # forkserver + 2 decode workers (+ multiprocessing's resource tracker)
    _kill_and_check_nothing_survives(proc, lambda: done_dir.is_dir() and any(done_dir.glob("*.json")),
                                     "wam-cache build", min_children=3)


@pytest.mark.slow
@linux_only
def test_sigkill_of_training_leaves_no_dataloader_worker_or_forkserver(demo_dataset, tmp_path_factory, tmp_path):
    path, _, test_logs = ensure_trainer_cache(demo_dataset, tmp_path_factory.getbasetemp())
    out = tmp_path / "run"
    settings = ["train.global_batch_size=4", "train.micro_batch_size=2", "train.checkpoint_every=1",
                "train.keep_checkpoints=2", "data.num_workers=2", "data.start_method=forkserver",
                f"data.val_logs={json.dumps(test_logs)}", "train.max_steps=100000"]
    proc = subprocess.Popen(
        [sys.executable, "-c", TRAIN_CLI, "run", "--config", str(REPO / "configs/demo.yaml"), "--cache", str(path),
         "--out", str(out), "--quiet", *[a for s in settings for a in ("--set", s)]],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=REPO)
    _kill_and_check_nothing_survives(proc, lambda: bool(list_checkpoints(out / "checkpoints")), "wam-train run",
                                     min_children=3)


# ---- temp files ---------------------------------------------------------------------------------------------


def _dead_pid() -> int:
    """The pid of a process of this host that has ended (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _plant(folder: Path, name: str, pid: int) -> Path:
    """A temp file as an atomic write of ``name`` by process ``pid`` of this host names it."""
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / f".{name}.{pid}@{socket.gethostname()}.{uuid.uuid4().hex}.tmp"
    p.write_bytes(b"half a file")
    return p


def _plant_every_kind(store: Path, pid: int) -> list[Path]:
    return [_plant(store / schema.DONE_DIR, "shard_00000.json", pid),
            _plant(store / schema.INDEX_DIR, "frames.parquet", pid),
            _plant(store, "manifest.json", pid),
            _plant(store, "build_report.json", pid),
            _plant(store / "features" / "c" / "0" / "0" / "0", "0", pid)]


@pytest.fixture(scope="module")
def built(demo_dataset, tmp_path_factory):
    ds = demo_dataset
    out = tmp_path_factory.mktemp("leftovers") / "c.zarr"
    w, h = ds.image_size
    args = ["build", "--split", ds.test_split, "--data-root", ds.root, "--devkit-root", ds.devkit_root, "--out", out,
            "--teacher", "tiny", "--teacher-option", "feature_dim=16", "--frames-per-shard", "4", "--workers", "0",
            "--source-size", f"{w}x{h}", "--device", "cpu"]
    r = _cli(CACHE_CLI, *args)
    assert r.returncode == 0, r.stderr
    return out, args


@pytest.mark.slow
def test_a_resume_removes_the_temp_files_of_killed_writers_and_keeps_live_ones(built):
    out, args = built
    stale = _plant_every_kind(out, _dead_pid())
    live = _plant_every_kind(out, os.getpid())  # this test process: a writer that still runs
    r = _cli(CACHE_CLI, *args)  # the same build again: a resume over the finished store
    assert r.returncode == 0, r.stderr
    assert [p for p in stale if p.exists()] == []
    assert all(p.exists() for p in live)
    for p in live:
        p.unlink()
    assert _cli(CACHE_CLI, "verify", out).returncode == 0


def test_finalize_removes_the_temp_files_of_killed_writers(built):
    out, _ = built
    (out / schema.MANIFEST).unlink()  # every shard done, not finalized: finalize runs for real
    stale = _plant_every_kind(out, _dead_pid())
    live = _plant(out / schema.INDEX_DIR, "frames.parquet", os.getpid())
    # An earlier version's temp name records no writer: in the shard folders (nothing writes there once every
    # shard is done) it goes; elsewhere once it is older than any write takes.
    unknown_shard = out / schema.DONE_DIR / f".shard_00001.json.{uuid.uuid4().hex}.tmp"
    unknown_old = out / f".build_report.json.{uuid.uuid4().hex}.tmp"
    unknown_new = out / schema.INDEX_DIR / f".frames.parquet.{uuid.uuid4().hex}.tmp"
    for p in (unknown_shard, unknown_old, unknown_new):
        p.write_bytes(b"x")
    hours_ago = time.time() - 2 * 3600
    os.utime(unknown_old, (hours_ago, hours_ago))
    r = _cli(CACHE_CLI, "finalize", out)
    assert r.returncode == 0, r.stderr
    assert (out / schema.MANIFEST).is_file()
    assert [p for p in [*stale, unknown_shard, unknown_old] if p.exists()] == []
    assert live.exists() and unknown_new.exists()
    live.unlink()
    unknown_new.unlink()


@pytest.mark.slow
def test_checkpoint_rotation_removes_temp_files_of_killed_saves(demo_dataset, tmp_path_factory, tmp_path):
    """Temp files of saves by a process that has ended (current and old names) are gone once the run's
    checkpoints rotate, a live writer's stays. One run of two 1-sample steps: the files are there before
    its first save, each save rotates."""
    path, _, _ = ensure_trainer_cache(demo_dataset, tmp_path_factory.getbasetemp())
    out = tmp_path / "run"
    ckpts = out / "checkpoints"
    ckpts.mkdir(parents=True)
    dead, host = _dead_pid(), socket.gethostname()
    stale = [ckpts / f".step-00000002.pt.tmp{dead}@{host}", ckpts / f".step-00000002.pt.tmp{dead}"]  # old name
    live = ckpts / f".step-00000002.pt.tmp{os.getpid()}@{host}"
    for p in (*stale, live):
        p.write_bytes(b"half a checkpoint")
    settings = ["train.global_batch_size=1", "train.micro_batch_size=1", "data.num_workers=0",
                "train.checkpoint_every=1", "train.keep_checkpoints=2", "train.max_steps=2"]
    sets = [a for s in settings for a in ("--set", s)]
    r = _cli(TRAIN_CLI, "run", "--config", REPO / "configs/demo.yaml", "--cache", path, "--out", out, "--quiet",
             *sets)  # saves steps 1 and 2, rotating after each
    assert r.returncode == 0, r.stderr
    assert [s for s, _ in list_checkpoints(ckpts)] == [1, 2]
    assert [p for p in stale if p.exists()] == [] and live.exists()
