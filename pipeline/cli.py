"""`wam-cache`: command-line entry point of the cache pipeline. Only parses arguments and calls library code.

Library errors (all rooted in builtin exception types, and in the package roots named below) become one
clear line on stderr and exit code 2.
"""

from __future__ import annotations

import sys
from typing import Any, Callable
from pathlib import Path

import click

from wamcore.cli import ErrorReportingGroup


# The root error of every package this CLI runs (by name: `--help` imports none of them).
PACKAGE_ERRORS = ("cache.errors.CacheError", "pipeline.errors.PipelineError", "navsim_io.errors.NavsimInputError",
                  "demoworld.errors.DemoDataError")


@click.group(cls=ErrorReportingGroup, package_errors=PACKAGE_ERRORS)
def main() -> None:
    """Build, inspect and verify Latent-WAM feature caches from NAVSIM/OpenScene logs."""


# Commands are defined below, one per sub-command; each only parses arguments and calls pipeline/cache code.


# ---- build / finalize / inspect / verify (the cache) ---------------------------------------------------------
def _key_values(values: tuple[str, ...], hint: str) -> dict[str, str]:
    options = {}
    for item in values:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise click.BadParameter(f"expected key=value, got {item!r}", param_hint=hint)
        options[key] = raw
    return options


def _teacher_options(values: tuple[str, ...]) -> dict[str, str]:
    # Kept as strings: the build parses each against the teacher's constructor (its types and ranges).
    return _key_values(values, "--teacher-option")


def _storage_options(values: tuple[str, ...]) -> dict:
    import yaml

    # 64 -> int, 0.5 -> float, true -> bool, {a: b} -> dict, else str (fsspec's options are free-form)
    return {k: yaml.safe_load(v) for k, v in _key_values(values, "--storage-option").items()}


_storage_option = click.option(
    "--storage-option", "storage_options", multiple=True, metavar="KEY=VALUE",
    help="fsspec option for a cache URL (s3://...), repeatable: endpoint_url=http://host:9000, key=..., "
         "secret=..., anon=true. Default: the AWS SDK's and fsspec's environment (AWS_ENDPOINT_URL, AWS_*, "
         "FSSPEC_S3_*).")


def default_workers() -> int:
    """Worker processes when ``--workers`` is not given: one core left for the main process, at most 8."""
    import os

    return max(1, min(8, (os.cpu_count() or 2) - 1))


def _parse_wxh(value: str) -> tuple[int, int]:
    """A user's ``WIDTHxHEIGHT`` (how image sizes are usually written) as the (height, width) code uses."""
    w, sep, h = value.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit():
        raise click.BadParameter(f"expected WIDTHxHEIGHT, e.g. 1920x1080, got {value!r}")
    return (int(h), int(w))


def _split_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """Which samples: a NAVSIM split (or a scene-filter YAML) of an OpenScene data root; build and needed-images."""
    for option in reversed([
        click.option("--split", help="NAVSIM split name (navtrain, navtest, ...), read from the devkit checkout."),
        click.option("--split-file", type=click.Path(dir_okay=False), help="A scene-filter YAML instead of --split."),
        click.option("--data-split", help="navsim_logs/ subfolder for --split-file (default: inferred from its logs)."),
        click.option("--data-root", type=click.Path(file_okay=False),
                     help="OpenScene data root (default $OPENSCENE_DATA_ROOT)."),
        click.option("--devkit-root", type=click.Path(file_okay=False),
                     help="NAVSIM devkit checkout (default $NAVSIM_DEVKIT_ROOT)."),
    ]):
        command = option(command)
    return command


@main.command("build")
@_split_options
@click.option("--out", type=click.Path(),
              help="Output store (default $NAVSIM_EXP_ROOT/caches/<split>_<teacher>.zarr; ./caches/ when unset).")
@click.option("--teacher", default="worldmirror", show_default=True,
              help="Registered teacher: worldmirror, vggt, tiny; or none: no teacher is loaded and the cache holds "
                   "no features (for eval/predict, not for training with geometry distillation).")
@click.option("--teacher-weights", type=click.Path(), help="Local checkpoint (file or folder) of the teacher.")
@click.option("--teacher-option", "teacher_options", multiple=True, metavar="KEY=VALUE",
              help="Teacher constructor option, repeatable (e.g. feature_dim=64 for tiny).")
@click.option("--device", default="auto", show_default=True,
              help="Teacher device: auto (cuda when torch sees a GPU, else cpu), cpu, cuda or cuda:N.")
@click.option("--batch-size", default=8, show_default=True, type=int, help="Frames per teacher call.")
@click.option("--workers", default=None, type=int,
              help="Worker processes that scan and plan the logs, then decode the images (default: CPUs - 1, at "
                   "most 8).")
@click.option("--num-shards", default=1, show_default=True, type=int,
              help="Number of cooperating build processes (e.g. a Slurm array's size).")
@click.option("--shard-index", default=0, show_default=True, type=int,
              help="This process's index: it fills the store's shards k with k % num-shards == shard-index.")
@click.option("--strict", is_flag=True, help="Fail on the first bad input frame instead of recording it invalid.")
@click.option("--frames-per-shard", default=32, show_default=True, type=int, help="Frames per Zarr shard.")
@click.option("--feature-dtype", default="float16", show_default=True,
              type=click.Choice(["float16", "float32", "int8"]),
              help="int8: 8-bit codes with float32 scales, half the bytes of float16 (docs/design.md).")
@click.option("--feature-quant", default="token_channel", show_default=True,
              type=click.Choice(["token", "token_channel"]),
              help="--feature-dtype int8: a scale per token, or per channel and token (ViT outlier channels).")
@click.option("--image-codec", default="none", show_default=True, type=click.Choice(["none", "zstd"]),
              help="How the crops are stored: none reads fastest; zstd is smaller when features are small.")
@click.option("--source-size", default=None, help="WxH of the camera images (default 1920x1080).")
@click.option("--resize-filter", default="area", show_default=True,
              type=click.Choice(["area", "linear", "pil_bicubic"]),
              help="How the images are resized before the crop: pil_bicubic is what the public Latent-WAM "
                   "release's image processor does (a cache for model.variant released).")
@click.option("--executor", default="local", show_default=True, type=click.Choice(["local", "ray"]),
              help="Who builds the shards: this process, or Ray tasks over a cluster (pip install 'latent-wam[ray]').")
@click.option("--address", default=None, help="Ray cluster to join with --executor ray: auto (the cluster of "
              "`ray start` on this machine) or HEAD_HOST:6379; default: a local Ray instance.")
@click.option("--max-retries", default=2, show_default=True, type=click.IntRange(min=0),
              help="--executor ray: times a failed shard is retried before it is reported failed.")
@click.option("--shards-per-task", default=4, show_default=True, type=click.IntRange(min=1),
              help="--executor ray: shards per Ray task (a GPU task loads the teacher once for all of them).")
@click.option("--ray-num-cpus", default=None, type=click.FloatRange(min=0),
              help="--executor ray: CPUs per task (default --workers + 1).")
@click.option("--ray-num-gpus", default=None, type=click.FloatRange(min=0),
              help="--executor ray: GPUs per task (default 1 with --device cuda, or auto on a cluster with GPUs; "
                   "else 0).")
@_storage_option
def build_cmd(split, split_file, data_split, data_root, devkit_root, out, teacher, teacher_weights, teacher_options,
              device, batch_size, workers, num_shards, shard_index, strict, frames_per_shard, feature_dtype,
              feature_quant, image_codec, source_size, resize_filter, executor, address, max_retries,
              shards_per_task, ray_num_cpus, ray_num_gpus, storage_options) -> None:
    """Build (or resume) a feature cache: plan, create, fill this process's shards, finalize when all are done.
    --out may be a directory or an object-store URL (s3://bucket/prefix/name.zarr). Exit status 1 when shards
    kept failing (they are listed; re-run to retry them)."""

    from pipeline.build import run_build
    from pipeline.build_config import BuildConfig, RayConfig
    from cache.preprocess import PreprocessConfig

    if out is None:
        from wamcore.paths import default_cache_path

        out = default_cache_path(teacher, split=split, split_file=split_file)
    if workers is None:
        workers = default_workers()
    pp = PreprocessConfig(interpolation=resize_filter, **({} if source_size is None else
                                                          {"source_hw": _parse_wxh(source_size)}))
    cfg = BuildConfig(
        out=out, split=split, split_file=split_file, data_split=data_split, data_root=data_root,
        devkit_root=devkit_root, teacher=teacher, teacher_weights=teacher_weights,
        teacher_options=_teacher_options(teacher_options), device=device, batch_size=batch_size,
        workers=workers, num_shards=num_shards, shard_index=shard_index, strict=strict,
        frames_per_shard=frames_per_shard, feature_dtype=feature_dtype, feature_quant=feature_quant,
        image_codec=image_codec, preprocess=pp,
        storage_options=_storage_options(storage_options), executor=executor,
        ray=RayConfig(address=address, max_retries=max_retries, shards_per_task=shards_per_task,
                      num_cpus=ray_num_cpus, num_gpus=ray_num_gpus),
    )
    result = run_build(cfg)
    if result.failed_shards:
        sys.exit(1)


@main.command("finalize")
@click.argument("path", type=click.Path())
@_storage_option
def finalize_cmd(path, storage_options) -> None:
    """Check every shard is done, write the index and build report, consolidate metadata, write the manifest."""
    from cache.location import CacheLocation
    from cache.finalize import finalize

    m = finalize(CacheLocation(path, _storage_options(storage_options)))
    click.echo(f"finalized {path}: {m['num_samples']} samples, {m['num_frames']} frames, {m['num_shards']} shards")


@main.command("inspect")
@click.argument("path", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of the summary.")
@click.option("--render", "render", metavar="SAMPLE", help="Draw this sample (token or index) to --out.")
@click.option("--out", type=click.Path(dir_okay=False), help="PNG file for --render.")
@_storage_option
def inspect_cmd(path, as_json, render, out, storage_options) -> None:
    """What a cache (a directory or a URL) holds: samples, frames, invalid frames, shards, arrays, teacher."""
    from cache.location import CacheLocation
    from cache.summary import describe, describe_json, format_summary

    opts = _storage_options(storage_options)
    if render is not None:
        from cache.render import render_sample

        if out is None:
            raise click.BadParameter("--render needs --out FILE.png", param_hint="--out")
        info = render_sample(path, render, out, storage_options=opts)
        click.echo(f"rendered sample {info['sample']} ({info['token']}) to {info['out']}: "
                   f"{info['trajectory_points_in_view']} trajectory points in {info['front_camera']}", err=True)
        return
    loc = CacheLocation(path, opts)
    click.echo(describe_json(loc) if as_json else format_summary(describe(loc)))


@main.command("verify")
@click.argument("path", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--skip-features", is_flag=True, help="Do not decode features (checksums still cover them).")
@_storage_option
def verify_cmd(path, as_json, skip_features, storage_options) -> None:
    """Check shard checksums, finite features and index consistency (a directory or a URL); exit 1 on any
    problem. Run it on a staged copy before training from it."""
    import json

    from cache.location import CacheLocation
    from cache.verify import verify_cache

    report = verify_cache(CacheLocation(path, _storage_options(storage_options)), check_features=not skip_features,
                          progress=True)
    click.echo(json.dumps(report.to_dict(), indent=1) if as_json else report.summary())
    if not report.ok:
        sys.exit(1)


@main.command("import-release")
@click.argument("src", type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(), help="Output store (a new directory, or one to resume).")
@click.option("--feature-dtype", default="float16", show_default=True, type=click.Choice(["float16", "int8"]),
              help="How the release's float32 tokens are stored: float16, or 8-bit codes with a scale per token "
                   "and channel (as build --feature-dtype int8). The cast error is printed and kept in "
                   "build_report.json.")
@click.option("--frames-per-shard", default=32, show_default=True, type=click.IntRange(min=1),
              help="Frames per shard of the new store.")
@click.option("--trust-pickle", is_flag=True,
              help="Read the release's v1 layout, gzip pickles: loading a pickle runs any code its writer put in "
                   "it, so only for a cache you trust. Not needed for the sharded layout (safetensors + Parquet).")
@click.option("--workers", default=None, type=click.IntRange(min=1),
              help="Processes that check, read, convert and write shards, one writer per shard (default: CPUs - 1, "
                   "at most 8).")
def import_release_cmd(src, out, feature_dtype, frames_per_shard, trust_pickle, workers) -> None:
    """Convert a cache written by the public Latent-WAM release (SRC) into a cache of ours (--out), resumable
    like a build; the result passes `wam-cache verify`.

    \b
    Layouts read:
      sharded  manifest.json, schema.json, meta/*.parquet, images/ and geometry/ safetensors shards; every
               file is checked against the manifest's SHA-256 before it is used
      v1       LOG/TOKEN/latent_wam_features_v1.gz + latent_wam_targets_v1.gz gzip pickles (--trust-pickle);
               raw frames are cut by our own resize + crop, frames shared by samples stored once (keyed by
               the SHA-256 of their image and geometry bytes)

    Features are the release's tokens 7.. (its 7 special tokens dropped). What the release does not hold is
    not made up: camera calibration (intrinsics, cam2ego) and ego poses are stored as NaN, frames' log
    indices as -1, and for v1 the timestamps are each frame's rank in its log and frames other than a
    sample's current one are named v1-<content SHA-256>; the store's `source` attribute (not_in_release)
    lists each. There is no --data-root: nothing is read from NAVSIM logs (docs/release_caches.md)."""

    from .import_release import ImportOptions, import_release

    if workers is None:
        workers = default_workers()
    import_release(ImportOptions(src=src, out=out, feature_dtype=feature_dtype, frames_per_shard=frames_per_shard,
                                 trust_pickle=trust_pickle, workers=workers))


@main.command("needed-images")
@_split_options
@click.option("--missing-only", is_flag=True, help="List only the images absent under the data root.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Worker processes that scan and plan the logs (default: CPUs - 1, at most 8).")
@click.option("--out", type=click.Path(dir_okay=False),
              help="Write the list to this file instead of stdout: plain member paths, one a line, for tar -T.")
@click.option("--archive-prefix", default="openscene-v1.1/sensor_blobs/", show_default=True,
              help="Prefix of every path in --out: the folder OpenScene's sensor archives hold the data splits in "
                   "(check with tar -tzf ARCHIVE | head -1); '' writes paths relative to sensor_blobs/.")
def needed_images_cmd(split, split_file, data_split, data_root, devkit_root, missing_only, workers, out,
                      archive_prefix) -> None:
    """List the camera images the split's Latent-WAM samples need (cameras L0/F0/R0 at every frame offset,
    -3, 0, +4, +8), sorted, each once, and which are absent under the data root.

    NAVSIM's navtrain sensor download holds only the current and history frames; the +4/+8 frames the world
    model predicts come from the full trainval camera archives. Without --out, stdout gets one path a line
    relative to $OPENSCENE_DATA_ROOT/sensor_blobs (e.g. trainval/LOG/CAM_F0/FILE.jpg), a tab and "missing"
    after absent ones, and the summary goes to stderr. With --out the file holds only paths, each with
    --archive-prefix in front, and stdout gets the summary. Fetch the missing images with

    \b
      wam-cache needed-images --split navtrain --missing-only --out list.txt
      for k in $(seq 0 199); do tar -xzf openscene_sensor_trainval_camera_$k.tgz \\
          -C "$OPENSCENE_DATA_ROOT" --strip-components=1 -T list.txt; done

    --strip-components=1 drops "openscene-v1.1/", so the images land in $OPENSCENE_DATA_ROOT/sensor_blobs/,
    beside the navtrain download's; tar says "Not found in archive" for the listed images another archive
    holds, and exits 2. Run needed-images again to check that nothing is missing."""
    import os

    from .needed_images import format_summary, needed_images, write_list

    result = needed_images(split=split, split_file=split_file, data_split=data_split, data_root=data_root,
                           devkit_root=devkit_root, progress=True,
                           workers=default_workers() if workers is None else workers)
    listed = result.missing if missing_only else result.images
    if out is not None:
        write_list(out, listed, archive_prefix)
        click.echo(format_summary(result))
        click.echo(f"wrote {len(listed)} paths to {out}")
        return
    try:
        for im in listed:
            click.echo(f"{im.path}\tmissing" if im.missing else im.path)
    except BrokenPipeError:  # the reader stopped early (| head): not an error of this command
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit-time flush cannot fail
        sys.exit(0)
    click.echo(format_summary(result), err=True)


@main.command("metric-cache")
@_split_options
@click.option("--out", type=click.Path(file_okay=False), required=True,
              help="Folder of the metric cache (metric_cache.npz + manifest.json).")
def metric_cache_cmd(split, split_file, data_split, data_root, devkit_root, out) -> None:
    """Write the metric cache of a split: per sample, the logged future poses, the annotated boxes and the
    traffic-light states over the next 4 s and, where the data root has world records (the demo world), the
    road, stop lines and scene labels. `wam-train eval --metric-cache` scores plans against it
    (docs/driving_score.md)."""
    from .metric_cache import build_metric_cache

    m = build_metric_cache(out, split=split, split_file=split_file, data_split=data_split, data_root=data_root,
                           devkit_root=devkit_root, progress=True)
    click.echo(f"wrote {out}: {m['num_samples']} samples from {m['num_logs']} logs "
               f"({m['logs_with_world_record']} with a world record)")


@main.command("demo-data")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--logs", "num_logs", type=click.IntRange(min=2), default=4, show_default=True, help="Number of logs.")
@click.option("--frames-per-log", type=click.IntRange(min=14), default=40, show_default=True,
              help="Frames per log (2 Hz).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed; the data is a pure function of it.")
@click.option("--image-size", default="1920x1080", show_default=True, help="Rendered image size WxH.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Processes (default: CPU count, at most --logs).")
@click.option("--navtrain-style-images", is_flag=True,
              help="Write the train logs' images only for their scenes' current and history frames, as NAVSIM's "
                   "navtrain sensor download holds them (the test logs keep every image); recorded in "
                   "demo_world.json.")
@click.option("--world", type=click.Choice(["events", "cruise"]), default="events", show_default=True,
              help="events: stop gates and obstacles that only the cameras show shape the ego's future; cruise: the "
                   "first demo world (no events; the speed varies in slow waves). Recorded in demo_world.json.")
def demo_data(out: Path, num_logs: int, frames_per_log: int, seed: int, image_size: str, workers: int | None,
              navtrain_style_images: bool, world: str) -> None:
    """Write a synthetic dataset in NAVSIM/OpenScene's exact layout to OUT (logs, 8-camera images, split files)."""
    import os
    import time

    from demoworld.dataset import write_demo_dataset

    try:
        w, h = (int(v) for v in image_size.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WxH such as 1920x1080, got {image_size!r}",
                                 param_hint="--image-size") from None
    if workers is None:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        workers = max(1, min(cpus, num_logs))
    start = time.perf_counter()
    ds = write_demo_dataset(out, num_logs=num_logs, frames_per_log=frames_per_log, seed=seed, image_size=(w, h),
                            workers=workers, progress=True, navtrain_style_images=navtrain_style_images, world=world)
    elapsed = time.perf_counter() - start
    images = ds.num_images
    style = " (train logs: current and history frames only, navtrain-style)" if navtrain_style_images else ""
    click.echo(f"wrote {num_logs} logs x {frames_per_log} frames of the {world} world, "
               f"{images} images ({w}x{h}){style} "
               f"to {ds.root} in {elapsed:.1f} s")
    click.echo(f"splits: {ds.train_split} ({len(ds.train_logs)} logs), {ds.test_split} ({len(ds.test_logs)} logs), "
               f"data split {ds.data_split!r}")
    click.echo(f"use it with: export OPENSCENE_DATA_ROOT={ds.root.resolve()} "
               f"NAVSIM_DEVKIT_ROOT={ds.devkit_root.resolve()}")


if __name__ == "__main__":  # `python -m pipeline.cli` (keep this block last)
    main(prog_name="wam-cache")
