"""The split's scan and the build's planning at navtrain's size (issue 26 item 1): ``wam-cache needed-images``
over worlds of N logs, its wall time and peak memory against N and the worker count, and how each grows with N.

The world: a small embedded demo world (``wam-cache demo-data``: 4 logs x ``--frames-per-log`` frames at
480x270, seed 0) whose logs are cloned into N logs of a ``trainval`` data split, each clone a copy of source log
``i % 4`` with its own log name (``scale_<i>``) and tokens (every frame's ``token``, and ``sample_prev`` /
``sample_next``, suffixed ``_<i>``), and a scene filter per N listing its first N logs (NAVSIM windows of 4 + 10
frames, interval 1). The clones share the source's images: by default each clone's camera folder is a symlink
to its source log's and its ``data_path``s name the clone (``scale_<i>/CAM_F0/<file>.jpg``), so the image list,
its sort and its existence checks grow with N as navtrain's do (``--shared-images``: one symlink
``sensor_blobs/trainval`` to the source's folder and the source's ``data_path``s, so every N lists only the
source's images, 1,416 at 120 frames). Each clone also gets the source's world record under its name and
tokens (for a later metric cache). navtrain has 103,288 samples in 1,192 logs (86.7 per log); 120-frame logs
give 107 per log: the density the world has is printed with the table.

Per N and worker count W, in a fresh process each (so the memory is that command's):
``wam-cache needed-images --split-file <N logs> --data-root <world> --workers W --out /dev/null``, which runs the
split's log scan (pipeline.splits ``filter_scenes``) and the build's planning (pipeline.build_plan
``plan_samples``), both over W processes (pipeline.log_pool: only with at least MIN_LOGS_PER_WORKER = 16 logs
per process, so W = 2 uses two processes from N = 32 on). Reported: seconds, logs/s, peak memory, the speed-up
of W = 2 over W = 1, and per figure the exponent b of the least-squares fit log(y) = a + b log(N) (b = 1: linear).

Memory, the process tree (the command, the forkserver and its pool workers): every 0.1 s the tree is found
through /proc's parent ids and each process's VmRSS, Pss (/proc/PID/smaps_rollup: shared pages split between
the processes sharing them) and VmHWM (its own peak RSS, exact) are read; the table's "peak RSS" is the largest
sampled sum of VmRSS over the tree, "largest process" the largest VmHWM; the JSON also has the sampled Pss
peak, the sum of the processes' VmHWM (an upper bound of the tree's peak) and the kernel's ru_maxrss of the
command (``/usr/bin/time -v``, else ``getrusage(RUSAGE_CHILDREN)`` in a wrapper process: the command and the
descendants it waited for, not the pool workers, whom the forkserver reaps). Page cache warm (the logs were
just written). The fixed cost of a command (starting Python, importing the pipeline) is measured once and
printed below the table.

    .venv/bin/python benchmarks/bench_scale.py [--logs 75 150 300 600 1192] [--workers 1 2] [--frames-per-log 120]
        [--repeats 1] [--out DIR] [--keep] [--shared-images] [--json scale.json] [--md scale.md]

Minutes at the default sweep (one process read ~10 logs/s at N = 20 on a 2-core VM; ~0.65 MB of log pickle
per log, ~0.8 GB at 1,192): a benchmark, not a test. The world is kept in ``--out`` when the run stops early, and
reused when its parameters are the same, so a re-run resumes; ``--keep`` keeps it after a finished run too.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _common import describe_machine
from pipeline.log_pool import MIN_LOGS_PER_WORKER

BIN = Path(sys.executable).parent
NAVTRAIN_LOGS, NAVTRAIN_SAMPLES = 1192, 103_288
SOURCE_LOGS, SOURCE_SEED, SOURCE_IMAGE_SIZE = 4, 0, "480x270"
DATA_SPLIT = "trainval"  # the clones' data split, navtrain's
WORLD_FORMAT = 1  # of world.json: a world written by another version of this script is not reused
SAMPLE_EVERY_S = 0.1  # how often the process tree's memory is read
TIME_BIN = Path("/usr/bin/time")


# ------------------------------------------------------------------------------------------------------- the world


@dataclass(frozen=True)
class World:
    """The cloned world: its data root and the names of its logs, in clone (= name) order."""

    root: Path
    source: Path  # the demo world the logs are cloned from
    log_names: list[str]

    def split_file(self, n: int) -> Path:
        return self.root / "splits" / f"scale_{n}.yaml"


def world_params(frames_per_log: int, shared_images: bool) -> dict[str, Any]:
    return {"format": WORLD_FORMAT, "source": {"logs": SOURCE_LOGS, "frames_per_log": frames_per_log,
                                               "image_size": SOURCE_IMAGE_SIZE, "seed": SOURCE_SEED},
            "data_split": DATA_SPLIT, "image_paths": "shared" if shared_images else "per-log"}


def prepare_world(out: Path, num_logs: int, frames_per_log: int, shared_images: bool, log: Path) -> World:
    """``out/source`` (the demo world) and ``out/world`` (``num_logs`` clones and a scene filter per N), each
    reused when already written with the same parameters; SystemExit when ``out`` holds a world of others."""
    params = world_params(frames_per_log, shared_images)
    marker = out / "world.json"
    if marker.is_file():
        have = json.loads(marker.read_text())
        if have != params:
            raise SystemExit(f"{out} holds a world of other parameters ({have}, not {params}): choose another --out "
                             f"or delete it")
    else:
        if (out / "source").exists() or (out / "world").exists():
            raise SystemExit(f"{out} holds a world without world.json: choose another --out or delete it")
        out.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps(params, indent=1))
    source = write_source(out / "source", frames_per_log, log)
    root = out / "world"
    names = clone_logs(source, root, num_logs, shared_images)
    return World(root, source, names)


def write_source(path: Path, frames_per_log: int, log: Path) -> Path:
    """The demo world (``wam-cache demo-data``, one process) unless a complete one is already there."""
    marker = path / "demo_world.json"
    if marker.is_file() and json.loads(marker.read_text()).get("complete"):
        return path
    t0 = time.perf_counter()
    _run([str(BIN / "wam-cache"), "demo-data", str(path), "--logs", str(SOURCE_LOGS), "--frames-per-log",
          str(frames_per_log), "--image-size", SOURCE_IMAGE_SIZE, "--seed", str(SOURCE_SEED), "--workers", "1"], log)
    print(f"source world: {SOURCE_LOGS} logs x {frames_per_log} frames in {time.perf_counter() - t0:.0f} s",
          file=sys.stderr, flush=True)
    return path


def _source_logs(source: Path) -> list[str]:
    meta = json.loads((source / "demo_world.json").read_text())
    return list(meta["train_logs"]) + list(meta["test_logs"])


def clone_logs(source: Path, root: Path, num_logs: int, shared_images: bool) -> list[str]:
    """Clones 0 .. num_logs - 1 of the source's logs under ``root`` (those already there kept: each pickle is
    written atomically), their sensor symlinks and world records, and the scene filters of every N."""
    meta = json.loads((source / "demo_world.json").read_text())
    src_split = meta["data_split"]
    src_names = _source_logs(source)
    logs_dir = root / "navsim_logs" / DATA_SPLIT
    sensors = root / "sensor_blobs" / DATA_SPLIT
    records = root / "world_records" / DATA_SPLIT
    for d in (logs_dir, records, root / "splits"):
        d.mkdir(parents=True, exist_ok=True)
    src_sensors = (source / "sensor_blobs" / src_split).resolve()
    if shared_images and not sensors.is_symlink():
        sensors.parent.mkdir(parents=True, exist_ok=True)
        sensors.symlink_to(src_sensors, target_is_directory=True)
    elif not shared_images:
        sensors.mkdir(parents=True, exist_ok=True)
    frames_of: dict[str, list[dict]] = {}
    names = [f"scale_{i:05d}" for i in range(num_logs)]
    t0, written = time.perf_counter(), 0
    for i, name in enumerate(names):
        src = src_names[i % len(src_names)]
        if not shared_images and not (sensors / name).is_symlink():
            (sensors / name).symlink_to(src_sensors / src, target_is_directory=True)
        record = records / f"{name}.json"
        src_record = source / "world_records" / src_split / f"{src}.json"
        if not record.is_file() and src_record.is_file():
            _atomic_write_bytes(record, json.dumps(clone_world_record(json.loads(src_record.read_text()), name, i))
                                .encode())
        target = logs_dir / f"{name}.pkl"
        if target.is_file():
            continue
        if src not in frames_of:
            with open(source / "navsim_logs" / src_split / f"{src}.pkl", "rb") as f:
                frames_of[src] = pickle.load(f)  # the demo world this script just wrote: trusted
        frames = clone_frames(frames_of[src], name, i, None if shared_images else (src, name))
        _atomic_write_bytes(target, pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))
        written += 1
    if written:
        print(f"cloned {written} logs in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return names


def clone_token(token: Any, index: int) -> Any:
    """A frame token of clone ``index``: the source's, suffixed; anything else (None) as it is."""
    return f"{token}_{index:05d}" if isinstance(token, str) else token


def clone_frames(frames: list[dict], name: str, index: int, rename: tuple[str, str] | None) -> list[dict]:
    """The source log's frames as clone ``index`` named ``name``: new log name and tokens, the rest shared
    (shallow copies); ``rename`` (source, clone) rewrites each camera's ``data_path`` to the clone's folder."""
    out = []
    for fr in frames:
        c = dict(fr)
        c["log_name"] = name
        for key in ("token", "sample_prev", "sample_next"):
            if key in c:
                c[key] = clone_token(c[key], index)
        if rename is not None and isinstance(c.get("cams"), dict):
            src, dst = rename
            c["cams"] = {cam: _renamed_camera(v, src, dst) for cam, v in c["cams"].items()}
        out.append(c)
    return out


def _renamed_camera(cam: Any, src: str, dst: str) -> Any:
    if not isinstance(cam, dict) or not isinstance(cam.get("data_path"), str):
        return cam
    path = cam["data_path"]
    if not path.startswith(f"{src}/"):
        raise SystemExit(f"unexpected data_path {path!r} in source log {src}: expected {src}/<camera>/<file>")
    return {**cam, "data_path": f"{dst}/{path[len(src) + 1:]}"}


def clone_world_record(body: dict[str, Any], name: str, index: int) -> dict[str, Any]:
    """The source log's world record under the clone's log name, its scene labels keyed by the clone's tokens."""
    labels = body.get("scene_labels", {})
    return {**body, "log_name": name, "scene_labels": {clone_token(k, index): v for k, v in labels.items()}}


def write_split(world: World, n: int) -> Path:
    """The scene filter of the world's first ``n`` logs, in the demo world's (NAVSIM's) format."""
    template = next((world.source / "navsim_devkit").rglob("scene_filter/*.yaml"))
    body = yaml.safe_load(template.read_text())
    body.update({"num_history_frames": 4, "num_future_frames": 10, "frame_interval": 1, "has_route": True,
                 "max_scenes": None, "log_names": world.log_names[:n], "tokens": None})
    path = world.split_file(n)
    _atomic_write_bytes(path, yaml.safe_dump(body, sort_keys=False).encode())
    return path


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _run(cmd: list[str], log: Path) -> None:
    """Run a command (its output appended to ``log``); SystemExit naming the log when it fails."""
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO).returncode
    if rc:
        raise SystemExit(f"{cmd[0]} {cmd[1]} failed (exit {rc}); see {log}")


# ----------------------------------------------------------------------------------------- measuring one command


def _children_by_parent() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        ppid = int(stat[stat.rindex(")") + 2:].split()[1])  # the fields after "(comm)": state, ppid, ...
        kids.setdefault(ppid, []).append(int(entry.name))
    return kids


def _tree(root: int) -> list[int]:
    kids, out, todo = _children_by_parent(), [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo.extend(kids.get(pid, []))
    return out


def _status_kb(pid: int, keys: tuple[str, ...]) -> dict[str, int]:
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                k = line.split(":", 1)[0]
                if k in keys:
                    out[k] = int(line.split()[1])
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    out["Pss"] = int(line.split()[1])
                    break
    except (OSError, ValueError):
        pass
    return out


def measure_command(cmd: list[str], log: Path) -> dict[str, Any]:
    """Run ``cmd`` (its output appended to ``log``, SystemExit when it fails): wall seconds, the process tree's
    memory (sampled, see the module docstring), the processes it had and the kernel's ru_maxrss of the command."""
    rusage_file = Path(tempfile.mkstemp(prefix="bench_scale_rusage_")[1])
    if TIME_BIN.is_file():
        wrapper, how = [str(TIME_BIN), "-v", "-o", str(rusage_file)], "/usr/bin/time -v"
    else:
        wrapper = [sys.executable, "-c", "import resource, subprocess, sys; rc = subprocess.call(sys.argv[2:]); "
                   "open(sys.argv[1], 'w').write('Maximum resident set size (kbytes): %d\\n' % "
                   "resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(rc)", str(rusage_file)]
        how = "getrusage(RUSAGE_CHILDREN) in a wrapper process"
    peak_rss = peak_pss = 0
    hwm: dict[int, int] = {}
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        proc = subprocess.Popen(wrapper + cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO)
        while proc.poll() is None:
            rss = pss = 0
            for pid in _tree(proc.pid):
                if pid == proc.pid:
                    continue  # the wrapper itself
                s = _status_kb(pid, ("VmRSS", "VmHWM"))
                rss += s.get("VmRSS", 0)
                pss += s.get("Pss", 0)
                hwm[pid] = max(hwm.get(pid, 0), s.get("VmHWM", 0))
            peak_rss, peak_pss = max(peak_rss, rss), max(peak_pss, pss)
            time.sleep(SAMPLE_EVERY_S)
        wall = time.perf_counter() - t0
    rc = proc.returncode
    text = rusage_file.read_text()
    rusage_file.unlink()
    if rc:
        raise SystemExit(f"{' '.join(cmd[:2])} failed (exit {rc}); see {log}")
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", text)
    mb = 1024 / 1e6  # kB -> MB
    return {"wall_s": wall, "tree_peak_rss_mb": peak_rss * mb, "tree_peak_pss_mb": peak_pss * mb,
            "largest_process_mb": max(hwm.values(), default=0) * mb, "sum_of_process_peaks_mb": sum(hwm.values()) * mb,
            "processes_seen": len(hwm), "command_ru_maxrss_mb": int(m.group(1)) * mb if m else None,
            "ru_maxrss_by": how, "load_average_before": load}


def best_of(repeats: int, fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """The fastest of ``repeats`` runs of ``fn`` (every run's seconds kept under ``walls_s``)."""
    runs = [fn() for _ in range(repeats)]
    best = min(runs, key=lambda r: r["wall_s"])
    return {**best, "walls_s": [r["wall_s"] for r in runs]}


# --------------------------------------------------------------------------------------------------- measurements
#
# A measurement is ``fn(Context) -> dict`` with at least ``wall_s`` and ``tree_peak_rss_mb`` (measure_command's
# dict and what else it finds), registered in MEASUREMENTS and chosen with --measure; the sweep calls it per N
# and W and tabulates it as needed-images is. Further ones issue 26 asks for, not written yet:
#   * "build-subset": `wam-cache build` of a fixed subset (--split-file of a few logs' tokens, tokens: [...]) of the
#     N-log world, with the tiny teacher (--source-size 480x270): the planning of a large split under a build;
#   * "reader-open": CacheReader(path) and its first get_batch on a cache of the N logs (built once per N, with
#     --teacher none or a tiny feature size), each in a fresh process;
#   * "trainer-start": `wam-train run` up to its first step on that cache (the sampler, the loader's workers).


@dataclass(frozen=True)
class Context:
    world: World
    n: int  # logs in the split
    split_file: Path
    workers: int
    log: Path  # the commands' output goes here


def processes_per_pool(n: int, workers: int) -> int:
    """The processes pipeline.log_pool reads n logs with: one (this one) when that leaves fewer than
    MIN_LOGS_PER_WORKER logs a process."""
    return max(1, min(workers, n // MIN_LOGS_PER_WORKER))


def measure_needed_images(ctx: Context) -> dict[str, Any]:
    """``wam-cache needed-images`` of the N-log split: the log scan and the build's planning."""
    cmd = [str(BIN / "wam-cache"), "needed-images", "--split-file", str(ctx.split_file), "--data-split", DATA_SPLIT,
           "--data-root", str(ctx.world.root), "--workers", str(ctx.workers), "--out", os.devnull]
    mark = ctx.log.stat().st_size if ctx.log.exists() else 0
    r = measure_command(cmd, ctx.log)
    with open(ctx.log) as f:
        f.seek(mark)
        text = f.read()
    m = re.search(r"(\d+) images needed \((\d+) samples, (\d+) frames", text)
    if m is None:
        raise SystemExit(f"no summary line in the output of needed-images; see {ctx.log}")
    return {**r, "images": int(m.group(1)), "samples": int(m.group(2)), "frames": int(m.group(3))}


MEASUREMENTS: dict[str, Callable[[Context], dict[str, Any]]] = {"needed-images": measure_needed_images}


def measure_startup(log: Path) -> dict[str, Any]:
    """The fixed cost of a needed-images command: Python started and the pipeline's modules it runs imported."""
    return measure_command([sys.executable, "-c", "import pipeline.cli, pipeline.needed_images"], log)


# -------------------------------------------------------------------------------------------------- the sweep


def sweep(world: World, logs: list[int], workers: list[int], names: list[str], repeats: int,
          log: Path) -> dict[str, dict[int, dict[int, dict[str, Any]]]]:
    """results[measurement][N][W], the worker counts of each N in turn (so the machine's drift falls on them
    alike)."""
    results: dict[str, dict[int, dict[int, dict[str, Any]]]] = {k: {} for k in names}
    for n in logs:
        split_file = write_split(world, n)
        for name in names:
            for w in workers:
                ctx = Context(world, n, split_file, w, log)
                r = best_of(repeats, partial(MEASUREMENTS[name], ctx))
                r.update(logs=n, workers=w, processes_per_pool=processes_per_pool(n, w), logs_per_s=n / r["wall_s"])
                results[name].setdefault(n, {})[w] = r
                print(f"{name} N={n} W={w}: {r['wall_s']:.2f} s, tree peak RSS {r['tree_peak_rss_mb']:.0f} MB, "
                      f"{r['processes_seen']} processes seen", file=sys.stderr, flush=True)
    return results


def fit_exponent(ns: list[int], ys: list[float | None]) -> float | None:
    """b of the least-squares fit log(y) = a + b log(N); None with fewer than two distinct N of positive y."""
    pts = [(math.log(n), math.log(y)) for n, y in zip(ns, ys) if y is not None and y > 0]
    if len({x for x, _ in pts}) < 2:
        return None
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def _f(v: float | None, digits: int = 2) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def markdown(name: str, res: dict[int, dict[int, dict[str, Any]]], workers: list[int],
             startup: dict[str, Any]) -> str:
    """One row per N: per W its processes, seconds, logs/s and peak RSS (largest process), then the speed-up of
    the second W over the first; the last row the fitted exponent of each figure."""
    ns = sorted(res)
    base, other = workers[0], workers[1] if len(workers) > 1 else None
    head = ["logs", "samples"]
    for w in workers:
        head += [f"W={w} processes", f"W={w} s", f"W={w} logs/s", f"W={w} peak RSS MB (largest process)"]
    if other is not None:
        head.append(f"speed-up W={other} / W={base}")
    lines = [f"**{name}: scan + planning against the number of logs**", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    speedups: list[float | None] = []
    for n in ns:
        cells = [str(n), str(res[n][base].get("samples", ""))]
        for w in workers:
            r = res[n][w]
            procs = str(r["processes_per_pool"])
            if w > 1 and r["processes_per_pool"] == 1:
                procs += f" (one process: N < {2 * MIN_LOGS_PER_WORKER})"
            cells += [procs, _f(r["wall_s"]), _f(r["logs_per_s"], 1),
                      f"{r['tree_peak_rss_mb']:.0f} ({r['largest_process_mb']:.0f})"]
        if other is not None:
            speedups.append(res[n][base]["wall_s"] / res[n][other]["wall_s"])
            cells.append(_f(speedups[-1]))
        lines.append("| " + " | ".join(cells) + " |")
    fit = ["exponent b", _f(fit_exponent(ns, [res[n][base].get("samples") for n in ns]))]
    for w in workers:
        col = [res[n][w] for n in ns]
        fit += ["", _f(fit_exponent(ns, [r["wall_s"] for r in col])),
                _f(fit_exponent(ns, [r["logs_per_s"] for r in col])),
                f"{_f(fit_exponent(ns, [r['tree_peak_rss_mb'] for r in col]))} "
                f"({_f(fit_exponent(ns, [r['largest_process_mb'] for r in col]))})"]
    if other is not None:
        fit.append(_f(fit_exponent(ns, speedups)))
    lines.append("| " + " | ".join(fit) + " |")
    r0 = res[ns[-1]][base]
    lines += ["", f"Density: {r0['samples']} samples in {ns[-1]} logs, {r0['samples'] / ns[-1]:.1f} per log "
              f"(navtrain: {NAVTRAIN_SAMPLES / NAVTRAIN_LOGS:.1f}); {r0['images']} images listed. "
              f"Fixed cost of a command (Python + the pipeline's imports): {startup['wall_s']:.2f} s, "
              f"{startup['tree_peak_rss_mb']:.0f} MB. Best of {len(r0['walls_s'])} run(s) each. "
              f"Peak RSS: the process tree's (command, forkserver, pool workers), sampled every {SAMPLE_EVERY_S} s; "
              f"largest process: its VmHWM. Processes: per pool (the scan's and the planning's), "
              f"min(W, N // {MIN_LOGS_PER_WORKER}), at least 1."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, nargs="+", default=[75, 150, 300, 600, 1192], help="the sweep's N")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="--workers of each command")
    ap.add_argument("--frames-per-log", type=int, default=120, help="frames of each source (and so cloned) log")
    ap.add_argument("--repeats", type=int, default=1, help="runs per N and W, the fastest reported")
    ap.add_argument("--measure", nargs="+", choices=sorted(MEASUREMENTS), default=["needed-images"])
    ap.add_argument("--shared-images", action="store_true",
                    help="one sensor symlink and the source's data_paths: the clones list the source's images only")
    ap.add_argument("--out", type=Path, help="the world's folder (default: a temporary one); reused when its "
                    "parameters are the same")
    ap.add_argument("--keep", action="store_true", help="keep the world after the run")
    ap.add_argument("--json", type=Path, help="write the machine, the world and every measurement here")
    ap.add_argument("--md", type=Path, help="write the markdown table here")
    args = ap.parse_args(argv)
    if min(args.logs) < 1 or min(args.workers) < 1 or args.repeats < 1:
        ap.error("--logs, --workers and --repeats must be positive")
    if args.frames_per_log < 14:
        ap.error("--frames-per-log must be >= 14 (a NAVSIM scene is 4 + 10 frames)")
    logs, workers = sorted(set(args.logs)), sorted(set(args.workers))
    machine = describe_machine()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_scale_"))
    out.mkdir(parents=True, exist_ok=True)
    log = out / "commands.log"
    t0 = time.perf_counter()
    world = prepare_world(out, max(logs), args.frames_per_log, args.shared_images, log)
    world_s = time.perf_counter() - t0
    startup = best_of(args.repeats, partial(measure_startup, log))
    results = sweep(world, logs, workers, args.measure, args.repeats, log)
    text = "\n".join(markdown(name, results[name], workers, startup) for name in args.measure)
    if args.json:
        report = {"machine": machine, "world": {**world_params(args.frames_per_log, args.shared_images),
                                                "root": str(world.root), "prepare_s": world_s},
                  "startup": startup, "results": {k: {str(n): {str(w): r for w, r in v.items()} for n, v in res.items()}
                                                  for k, res in results.items()}}
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    if args.md:
        args.md.write_text(text)
    print(text)
    if not args.keep:
        for part in ("world", "source", "world.json"):
            p = out / part
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
