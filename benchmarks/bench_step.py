"""The trainer's optimiser step on the CPU, this code against a baseline revision, in one run: seconds per step
and host reads of tensor values per step (each one a wait for the GPU on a GPU machine).

Both codes train the same config (default configs/demo.yaml with 2-sample micro-batches, 2 micro-steps per
step, no DataLoader workers) on the same cache, built once by the real build path from the synthetic world.
Each measurement is a subprocess that imports one code (the working tree, or a temporary git worktree of
``--baseline``), runs ``--warmup`` steps, then times ``--steps`` non-logging steps and counts the host reads
made in them (``item``, ``__bool__``, ``__float__``, ``tolist``, ``numpy``, ``cpu``, ...; the foreach AdamW's
step counters, which torch keeps on the host also on a GPU, are not counted). The two codes run in turn,
``--rounds`` times, so that drift of a shared machine falls on both; reported: the median step time of each,
their ratio, and reads per step.

    .venv/bin/python benchmarks/bench_step.py [--baseline HEAD] [--rounds 3] [--steps 6] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]  # the code a measurement imports comes from PYTHONPATH, not from here

READS = frozenset({"item", "__bool__", "__float__", "__int__", "__index__", "tolist", "numpy", "cpu", "__array__",
                   "__format__", "__repr__"})
OVERRIDES = ["train.global_batch_size=4", "train.micro_batch_size=2", "data.num_workers=0", "train.log_every=100000",
             "train.checkpoint_every=100000", "train.max_steps=1000"]


def measure(cache: str, out: str, warmup: int, steps: int) -> dict:
    """In the subprocess: seconds per step and host reads per step of the code on sys.path."""
    import time

    import torch
    from torch.overrides import TorchFunctionMode

    from latentwam import train
    from latentwam.config import load_experiment

    class Reads(TorchFunctionMode):
        def __init__(self, skip: set[int]) -> None:
            super().__init__()
            self.skip, self.count = skip, 0

        def __torch_function__(self, func, types, args=(), kwargs=None):
            if getattr(func, "__name__", "") in READS and not (args and id(args[0]) in self.skip):
                self.count += 1
            return func(*args, **(kwargs or {}))

    experiment = load_experiment(REPO / "configs/demo.yaml", OVERRIDES)
    ts = train.setup(experiment, cache, Path(out), train.init_distributed("cpu"), resume=False)
    start = getattr(train, "start_batches", None)  # this code prefetches; the baseline iterates the loader
    ts.batches = start(ts) if start is not None else iter(ts.data.loader)
    for _ in range(warmup):
        train.train_step(ts)
    times, reads = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        train.train_step(ts)
        times.append(time.perf_counter() - t0)
        skip = {id(s["step"]) for s in ts.optimizer.state.values()}
        with Reads(skip) as counter:
            train.train_step(ts)
        reads.append(counter.count)
    return {"step_s": statistics.median(times), "reads_per_step": statistics.median(reads),
            "grad_accum_steps": ts.data.grad_accum_steps, "threads": torch.get_num_threads()}


def run_code(code: Path, cache: Path, args) -> dict:
    with tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "PYTHONPATH": str(code), "OMP_NUM_THREADS": str(args.threads)}
        r = subprocess.run([sys.executable, __file__, "--measure", str(cache), "--out", out, "--warmup",
                            str(args.warmup), "--steps", str(args.steps)], cwd=code, env=env, capture_output=True,
                           text=True)
    if r.returncode:
        raise RuntimeError(f"measurement in {code} failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="HEAD", help="git revision to compare with (a temporary worktree)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=6, help="timed steps per measurement (as many counted)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--measure", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure:
        print(json.dumps(measure(args.measure, args.out, args.warmup, args.steps)))
        return
    from _common import build_demo_cache, describe_machine

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        cache = build_demo_cache(work / "world", logs=2, frames_per_log=24, feature_dim=64, image_size=(960, 540))
        base = work / "baseline"
        subprocess.run(["git", "worktree", "add", "--detach", str(base), args.baseline], cwd=REPO, check=True,
                       capture_output=True)
        try:
            rows: dict[str, list[dict]] = {"this code": [], f"baseline {args.baseline}": []}
            for _ in range(args.rounds):
                rows["this code"].append(run_code(REPO, cache, args))
                rows[f"baseline {args.baseline}"].append(run_code(base, cache, args))
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=REPO, capture_output=True)
    report = {"machine": describe_machine(), "config": "configs/demo.yaml", "overrides": OVERRIDES,
              "rows": {name: {"step_s_median": statistics.median(r["step_s"] for r in runs),
                              "step_s": [r["step_s"] for r in runs], "reads_per_step": runs[0]["reads_per_step"],
                              "grad_accum_steps": runs[0]["grad_accum_steps"]} for name, runs in rows.items()}}
    new, old = (report["rows"][k]["step_s_median"] for k in rows)
    report["step_time_ratio_new_over_baseline"] = new / old
    print(f"| code | s per step (median of {args.rounds}) | host reads per step |\n|---|---|---|")
    for name, row in report["rows"].items():
        print(f"| {name} | {row['step_s_median']:.3f} | {row['reads_per_step']:g} |")
    print(f"ratio this / baseline: {new / old:.3f}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
