"""The demo's claims across world seeds: ``scripts/demo.sh``'s pipeline on several seeds of the embedded world,
and a table of what it measures (docs/benchmarks.md "The demo across seeds").

Per seed, in ``--out/seed_<k>/`` and resumable step by step exactly as scripts/demo.sh is (the same commands
and sizes: 24 logs x 40 frames at 1920x1080, the tiny teacher at feature size 64, configs/demo.yaml for its
300 steps): the world, the train and test caches, the training run, the test split's metric cache, and
``wam-train eval --json`` on the held-out logs (``eval.json``). Minutes per seed on 2 cores (~10), so this is a
benchmark, not a test.

From the eval results: per seed and as mean and spread over the seeds, L2@4s overall and on the scenes whose
future only the cameras show (the world's ``red_gate_ahead`` and ``trailer_ahead`` labels), vision_reliance,
the NAVSIM-style score and its sub-scores, for the model, the ego-status MLP, constant velocity and the two
image variants; and issue 25's acceptance per seed: on both kinds of scene the model beats the ego-status MLP by
at least ``MARGIN`` in L2@4s (model <= (1 - MARGIN) x MLP) and in the score (model >= (1 + MARGIN) x MLP), and
with grey or other samples' crops it does not.

    python benchmarks/bench_seeds.py --seeds 0 1 2 --out bench_seeds --json seeds.json --md seeds.md
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _common import describe_machine

BIN = Path(sys.executable).parent
MARGIN = 0.25  # issue 25's acceptance: a 25% lead over the ego-status MLP on camera-only scenes
CAMERA_SCENES = ("red_gate_ahead", "trailer_ahead")  # the futures only the cameras show
PLANNERS = (("model", "model"), ("ego_mlp", "ego MLP"), ("constant_velocity", "CV"), ("images_grey", "grey"),
            ("images_shuffled", "others'"))
SUB_SCORES = ("no_at_fault_collisions", "drivable_area_compliance", "traffic_light_compliance", "ego_progress",
              "time_to_collision_within_bound", "comfort")


def _run(cmd: list[str], env: dict[str, str], log: Path) -> None:
    """Run one pipeline command (its output appended to ``log``); CalledProcessError when it fails."""
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, check=True, cwd=REPO)


def run_seed(seed: int, out: Path) -> dict[str, Any]:
    """scripts/demo.sh's steps for one seed in ``out`` (each resumed or skipped when done); the eval result."""
    data = out / "data"
    env = {**os.environ, "OPENSCENE_DATA_ROOT": str(data), "NAVSIM_DEVKIT_ROOT": str(data / "navsim_devkit")}
    log = out / "log.txt"
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    if not (data / ".demo_complete").exists():
        _run([str(BIN / "wam-cache"), "demo-data", str(data), "--logs", "24", "--frames-per-log", "40",
              "--seed", str(seed)], env, log)
        (data / ".demo_complete").touch()
    times["data_s"] = time.perf_counter() - t0
    for split in ("demo_train", "demo_test"):
        _run([str(BIN / "wam-cache"), "build", "--split", split, "--out", str(out / f"{split}.zarr"), "--teacher",
              "tiny", "--teacher-option", "feature_dim=64"], env, log)
    times["caches_s"] = time.perf_counter() - t0 - times["data_s"]
    run = out / "run"
    resume = ["--resume"] if (run / "checkpoints").is_dir() else []
    t1 = time.perf_counter()
    _run([str(BIN / "wam-train"), "run", "--config", "configs/demo.yaml", "--cache", str(out / "demo_train.zarr"),
          "--out", str(run), *resume], env, log)
    times["train_s"] = time.perf_counter() - t1
    metric = out / "demo_test_metric_cache"
    _run([str(BIN / "wam-cache"), "metric-cache", "--split", "demo_test", "--out", str(metric)], env, log)
    t2 = time.perf_counter()
    result = subprocess.run([str(BIN / "wam-train"), "eval", "--checkpoint", str(run), "--cache",
                             str(out / "demo_test.zarr"), "--fit-ego-baseline", str(out / "demo_train.zarr"),
                             "--metric-cache", str(metric), "--json"], env=env, cwd=REPO, check=True,
                            capture_output=True, text=True)
    times["eval_s"] = time.perf_counter() - t2
    (out / "eval.json").write_text(result.stdout)
    return {"seed": seed, "times": times, "eval": json.loads(result.stdout)}


def seed_row(r: dict[str, Any]) -> dict[str, Any]:
    """The numbers the table reports for one seed's eval result."""
    ev = r["eval"]
    ns, world = ev["navsim_style"], ev["by_scene_kind"]["world_events"]
    row: dict[str, Any] = {"seed": r["seed"], "num_samples": ev["num_samples"],
                           "vision_reliance": ev["vision_reliance"]}
    for key, _ in PLANNERS:
        row[f"l2_4s/{key}"] = ev[key]["l2_4s"]
        row[f"score/{key}"] = ns[key]["score"]
        for m in SUB_SCORES:
            row[f"{m}/{key}"] = ns[key][m]
    for scene in CAMERA_SCENES:
        g = world[scene]
        row[f"n/{scene}"] = g["num_samples"]
        for key, _ in PLANNERS:
            ok = not g["too_few_samples"]
            row[f"l2_4s/{scene}/{key}"] = g[key]["l2_4s"] if ok else None
            row[f"score/{scene}/{key}"] = g[key]["navsim_style"]["score"] if ok else None
    row["acceptance"] = acceptance(row)
    return row


def acceptance(row: dict[str, Any]) -> dict[str, Any]:
    """Issue 25's item 4 on one seed: per camera-only scene kind, whether the model leads the ego-status MLP by
    MARGIN in L2@4s and in the score, and whether each image variant loses that lead."""
    out: dict[str, Any] = {}
    for scene in CAMERA_SCENES:
        out[scene] = {f"{name}_leads": _leads(row, scene, key)
                      for name, key in (("model", "model"), ("grey", "images_grey"), ("shuffled", "images_shuffled"))}
        out[scene]["holds"] = bool(out[scene]["model_leads"] and out[scene]["grey_leads"] is False
                                   and out[scene]["shuffled_leads"] is False)
    out["holds"] = all(out[s]["holds"] for s in CAMERA_SCENES)
    return out


def _leads(row: dict[str, Any], scene: str, key: str) -> bool | None:
    """Whether planner ``key`` leads the ego-status MLP by MARGIN in L2@4s and in the score on ``scene``
    (None when a group has too few samples)."""
    l2, s = row[f"l2_4s/{scene}/{key}"], row[f"score/{scene}/{key}"]
    mlp_l2, mlp_s = row[f"l2_4s/{scene}/ego_mlp"], row[f"score/{scene}/ego_mlp"]
    if None in (l2, s, mlp_l2, mlp_s):
        return None
    return bool(l2 <= (1 - MARGIN) * mlp_l2 and s >= (1 + MARGIN) * mlp_s)


def _cell(v: Any) -> str:
    return "n/a" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)


def _stat(values: list[Any]) -> str:
    v = np.array([x for x in values if x is not None], float)
    return "n/a" if not len(v) else f"{v.mean():.3f} ± {v.std(ddof=1) if len(v) > 1 else 0.0:.3f}"


def markdown(rows: list[dict[str, Any]]) -> str:
    """One table per quantity: a column per planner, a row per seed and the mean ± standard deviation."""
    titles = [t for _, t in PLANNERS]
    sections = [("L2@4s [m], all held-out samples", "l2_4s/{}"), ("NAVSIM-style score, all samples", "score/{}")]
    sections += [(f"L2@4s [m], {s}", f"l2_4s/{s}/{{}}") for s in CAMERA_SCENES]
    sections += [(f"NAVSIM-style score, {s}", f"score/{s}/{{}}") for s in CAMERA_SCENES]
    sections += [(f"{m}, all samples", f"{m}/{{}}") for m in SUB_SCORES]
    lines = []
    for title, pattern in sections:
        lines += [f"**{title}**", "", "| seed | n | " + " | ".join(titles) + " |",
                  "|---|---|" + "---|" * len(titles)]
        scene = next((s for s in CAMERA_SCENES if f"/{s}/" in pattern), None)
        for r in rows:
            n = r[f"n/{scene}"] if scene else r["num_samples"]
            lines.append(f"| {r['seed']} | {n} | " + " | ".join(_cell(r[pattern.format(k)]) for k, _ in PLANNERS)
                         + " |")
        lines.append("| mean ± sd | | " + " | ".join(_stat([r[pattern.format(k)] for r in rows]) for k, _ in PLANNERS)
                     + " |")
        lines.append("")
    lines += ["**vision_reliance and acceptance** (model leads the MLP by 25% in L2@4s and score; grey / others' "
              "crops do not)", "", "| seed | vision_reliance | " + " | ".join(
                  f"{s}: model / grey / others' lead" for s in CAMERA_SCENES) + " | holds |", "|---|---|" +
              "---|" * (len(CAMERA_SCENES) + 1)]
    for r in rows:
        acc = r["acceptance"]
        cells = [" / ".join(_cell(acc[s][k]) for k in ("model_leads", "grey_leads", "shuffled_leads"))
                 for s in CAMERA_SCENES]
        lines.append(f"| {r['seed']} | {_cell(r['vision_reliance'])} | " + " | ".join(cells) + f" | {acc['holds']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, default=Path("bench_seeds"))
    ap.add_argument("--json", type=Path, default=None, help="write the machine and every seed's row (and times) here")
    ap.add_argument("--md", type=Path, default=None, help="write the markdown tables here")
    args = ap.parse_args(argv)
    results = []
    for seed in args.seeds:
        print(f"seed {seed} ...", file=sys.stderr, flush=True)
        results.append(run_seed(seed, args.out / f"seed_{seed}"))
        print(f"seed {seed}: {results[-1]['times']}", file=sys.stderr, flush=True)
    rows = [seed_row(r) for r in results]
    if args.json:
        args.json.write_text(json.dumps({"machine": describe_machine(("torch",)),
                                         "seeds": [{**row, "times": r["times"]} for row, r in zip(rows, results)]},
                                        indent=1))
    text = markdown(rows)
    if args.md:
        args.md.write_text(text)
    print(text)
    return 0 if all(r["acceptance"]["holds"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
