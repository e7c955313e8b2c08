"""One table of the key numbers of scripts/gpu_checks.sh's steps, from the JSON each step wrote.

Reads ``OUT/steps.tsv`` (one ``name<TAB>exit status<TAB>seconds<TAB>limit`` line per step, as the script writes
it) and ``OUT/<name>.json`` of the steps ``train`` (bench_train), ``plan`` (bench_plan), ``teacher``
(bench_teacher), ``features`` (bench_features --device-dequant) and ``build`` (bench_build); prints a markdown
table (step, what, numbers) and writes the same rows, with their numbers as data, to ``OUT/summary.json``
(or ``--json PATH``).
Standard library only. A missing or unreadable JSON is a row saying so.

    python3 benchmarks/gpu_report.py OUT [--json OUT/summary.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Callable

Row = dict[str, Any]


def _num(v: Any, fmt: str, unit: str = "") -> str:
    return "-" if v is None else f"{v:{fmt}}{unit}"


def train_rows(r: dict[str, Any]) -> list[Row]:
    rows = []
    for name, run in r.get("runs", {}).items():
        keys = ("samples_per_s", "data_wait_frac", "mfu", "peak_mem_gib", "compile_warmup_s", "mode")
        values = {k: run.get(k) for k in keys}
        if "samples_per_s" not in run:
            text = f"FAILED ({run.get('mode')}): {run.get('error')}"
        elif "data_wait_frac" not in run:  # bench_train's model_only run: the model's step alone
            text = (f"model only, {run['mode']}: {_num(run['samples_per_s'], '.1f')} samples/s, peak "
                    f"{_num(run.get('peak_mem_gib'), '.1f', ' GiB')}")
        else:
            text = (f"{run['mode']}: {_num(run['samples_per_s'], '.1f')} samples/s, data wait "
                    f"{_num(run.get('data_wait_frac'), '.1%')}, MFU {_num(run.get('mfu'), '.1%')}, peak "
                    f"{_num(run.get('peak_mem_gib'), '.1f', ' GiB')}, compile/warm-up "
                    f"{_num(run.get('compile_warmup_s'), '.1f', ' s')}")
            if "compiled_attempt" in run:
                text += f" (compiling failed: {run['compiled_attempt'].get('error')})"
        rows.append({"what": name, "values": values, "text": text})
    return rows


def plan_rows(r: dict[str, Any]) -> list[Row]:
    rows = []
    for name, v in r.get("variants", {}).items():
        values = {k: v.get(k) for k in ("median_ms", "p90_ms", "first_call_s", "max_abs_diff_vs_eager_m")}
        text = (f"FAILED: {v['error']}" if "error" in v else
                f"median {v['median_ms']:.2f} ms, p90 {v['p90_ms']:.2f} ms, first call {v['first_call_s']:.1f} s")
        rows.append({"what": f"{name} (batch 1, {r.get('dtype')})", "values": values, "text": text})
    for name, m in r.get("modules", {}).items():
        values = {k: m.get(k) for k in ("median_ms", "p90_ms", "mean_ms")}
        text = (f"FAILED: {m['error']}" if "error" in m else
                f"median {m['median_ms']:.2f} ms, p90 {m['p90_ms']:.2f} ms, mean {m['mean_ms']:.2f} ms")
        rows.append({"what": f"{name} alone (batch 1, {r.get('dtype')}, eager)", "values": values, "text": text})
    return rows


def teacher_rows(r: dict[str, Any]) -> list[Row]:
    g = r.get("gpu")
    if not g:
        return [{"what": "gpu", "values": {}, "text": "no GPU section in the JSON"}]
    rows = []
    for run in g.get("runs", []):
        values = {k: run.get(k) for k in ("ms_per_frame", "frames_per_s", "achieved_tflop_s", "peak_memory_gib")}
        text = (f"FAILED: {run['error']}" if "error" in run else
                f"{run['ms_per_frame']:.2f} ms/frame, {run['frames_per_s']:.1f} frames/s, "
                f"{run['achieved_tflop_s']:.0f} TFLOP/s, peak {run['peak_memory_gib']:.1f} GiB")
        rows.append({"what": f"full config, {run.get('batch_frames')} frames per call", "values": values, "text": text})
    a = g.get("bf16_vs_fp32")
    if a:
        rows.append({"what": "bf16 vs fp32 features", "values": a,
                     "text": f"mean cosine {a['mean_cosine']:.5f}, min {a['min_cosine']:.5f}"})
    return rows


def features_rows(r: dict[str, Any]) -> list[Row]:
    values = {k: r.get(k) for k in ("dequant_ms", "align_loss_ms_int8", "align_loss_ms_float16")}
    return [{"what": f"int8 dequantise, micro-batch {r.get('batch')}", "values": values,
             "text": f"{_num(r.get('dequant_ms'), '.2f', ' ms')}; L_align {_num(r.get('align_loss_ms_int8'), '.2f')} "
                     f"ms from int8, {_num(r.get('align_loss_ms_float16'), '.2f')} ms from float16"}]


def build_rows(r: dict[str, Any]) -> list[Row]:
    values = {k: r.get(k) for k in ("frames_per_s", "wall_over_slowest_stage", "slowest_stage", "process_wall_s")}
    cfg = r.get("config", {})
    return [{"what": f"build, teacher on {cfg.get('device')}, {cfg.get('workers')} decode workers", "values": values,
             "text": f"{_num(r.get('frames_per_s'), '.1f')} frames/s, wall / slowest stage "
                     f"{_num(r.get('wall_over_slowest_stage'), '.3f')} ({r.get('slowest_stage')})"}]


STEPS: dict[str, Callable[[dict[str, Any]], list[Row]]] = {
    "train": train_rows, "plan": plan_rows, "teacher": teacher_rows, "features": features_rows, "build": build_rows}


def read_steps(out: Path) -> dict[str, dict[str, Any]]:
    """name -> {rc, seconds, limit_s} from ``steps.tsv`` (absent: {})."""
    steps: dict[str, dict[str, Any]] = {}
    path = out / "steps.tsv"
    for line in (path.read_text().splitlines() if path.exists() else []):
        parts = line.split("\t")
        if len(parts) == 4:
            steps[parts[0]] = {"rc": int(parts[1]), "seconds": int(parts[2]), "limit_s": int(parts[3])}
    return steps


def report(out: Path) -> dict[str, Any]:
    steps = read_steps(out)
    rows: list[Row] = []
    for name in list(STEPS) + [n for n in steps if n not in STEPS]:
        st = steps.get(name)
        if st is not None:
            state = "ok" if st["rc"] == 0 else ("TIMED OUT" if st["rc"] == 124 else f"FAILED (exit {st['rc']})")
            rows.append({"step": name, "what": "step", "values": st,
                         "text": f"{state} in {st['seconds']} s (limit {st['limit_s']} s)"})
        path = out / f"{name}.json"
        if name not in STEPS or (st is None and not path.exists()):
            continue
        try:
            part = STEPS[name](json.loads(path.read_text()))
        except FileNotFoundError:
            part = [{"what": "results", "values": {}, "text": f"none: the step wrote no {path.name}"}]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            part = [{"what": "results", "values": {}, "text": f"unreadable {path.name}: {type(exc).__name__}: {exc}"}]
        rows += [{"step": name, **row} for row in part]
    return {"steps": steps, "rows": rows}


def markdown(summary: dict[str, Any]) -> str:
    lines = ["| step | what | numbers |", "|---|---|---|"]
    lines += [f"| {r['step']} | {r['what']} | {r['text'].replace('|', '/')} |" for r in summary["rows"]]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path, help="the folder of the steps' JSON files (the script's $OUT)")
    ap.add_argument("--json", type=Path, help="write the summary here (default: OUT/summary.json)")
    args = ap.parse_args(argv)
    summary = report(args.out)
    print(markdown(summary))
    (args.json or args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
