"""What a new user of both CLIs meets: a sample that is not in the cache is one line naming the valid range or
the closest tokens (inspect --render, visualize --sample); -h beside --help; --version equal to the code
version caches and checkpoints record; Ctrl-C during `wam-cache build` and `wam-train run` is one line saying
what was kept and how to go on, exit code 130, and the re-run / --resume continues from there.

The commands run as real processes (the error boundary, exit codes and signals are the process's).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from cache.errors import SampleNotFoundError
from cache import schema
from wamcore import faults
from cache.reader import CacheReader
from cache.shard_writer import CacheWriter
from latentwam.checkpoint import list_checkpoints, load_checkpoint
from wamcore.cli import ErrorReportingGroup
from wamcore.version import code_version_string

REPO = Path(__file__).resolve().parents[1]
CACHE_CLI = "from pipeline.cli import main; main(prog_name='wam-cache')"
TRAIN_CLI = "from latentwam.cli import main; main(prog_name='wam-train')"


def cli(program: str, *args, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", program, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def assert_one_error_line(out: subprocess.CompletedProcess, prog: str) -> str:
    """The process failed with exit code 2 and printed exactly one line: ``<prog>: error: ...``."""
    assert out.returncode == 2, (out.returncode, out.stderr)
    assert "Traceback" not in out.stderr and "terminate called" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), out.stderr
    return lines[0]


@pytest.fixture(scope="module")
def cache(trainer_cache):
    path, _, test_logs = trainer_cache
    return path, test_logs


def _near_miss(token: str) -> str:
    """``token`` with its last character changed: a typo of a real token."""
    return token[:-1] + ("0" if token[-1] != "0" else "1")


# ---- samples that are not in the cache ----------------------------------------------------------------------


@pytest.mark.slow
def test_render_names_the_valid_range_or_the_closest_tokens(cache, tmp_path):
    path, _ = cache
    reader = CacheReader(path, features=False)
    n = len(reader)
    png = tmp_path / "s.png"
    line = assert_one_error_line(cli(CACHE_CLI, "inspect", path, "--render", "999", "--out", png), "wam-cache")
    assert line.endswith(f"sample 999 is out of range: the cache has {n} samples (0..{n - 1})"), line
    line = assert_one_error_line(cli(CACHE_CLI, "inspect", path, "--render", "deadbeef", "--out", png), "wam-cache")
    assert "unknown sample token 'deadbeef'" in line and f"0..{n - 1}" in line, line
    typo = _near_miss(reader.tokens[5])
    line = assert_one_error_line(cli(CACHE_CLI, "inspect", path, "--render", typo, "--out", png), "wam-cache")
    assert f"unknown sample token '{typo}'; closest: {reader.tokens[5]}" in line, line
    assert not png.exists()
    # The same lookup accepts what is there (a sample by its token or index) and nothing else: 0..N-1.
    assert reader.resolve_sample(str(n - 1)) == n - 1 and reader.resolve_sample(reader.tokens[5]) == 5
    with pytest.raises(SampleNotFoundError, match=rf"sample -1 is out of range: .*0\.\.{n - 1}"):
        reader.resolve_sample("-1")
    ok = cli(CACHE_CLI, "inspect", path, "--render", reader.tokens[5], "--out", png)
    assert ok.returncode == 0 and f"rendered sample 5 ({reader.tokens[5]})" in ok.stderr, ok.stderr


@pytest.mark.slow
def test_visualize_names_the_valid_range_or_the_closest_tokens(cache, trained_run, tmp_path):
    path, _ = cache
    reader = CacheReader(path, features=False)
    n = len(reader)
    png = tmp_path / "a.png"
    base = ["visualize", "--checkpoint", trained_run, "--cache", path, "--out", png, "--sample", "0", "--sample"]
    line = assert_one_error_line(cli(TRAIN_CLI, *base, "999"), "wam-train")
    assert line.endswith(f"sample 999 is out of range: the cache has {n} samples (0..{n - 1})"), line
    line = assert_one_error_line(cli(TRAIN_CLI, *base, "deadbeef"), "wam-train")
    assert "unknown sample token 'deadbeef'" in line, line
    typo = _near_miss(reader.tokens[2])
    line = assert_one_error_line(cli(TRAIN_CLI, *base, typo), "wam-train")
    assert f"closest: {reader.tokens[2]}" in line, line
    assert not png.exists()


@pytest.mark.slow
def test_every_sample_and_layer_a_user_can_name_is_one_line_or_works(cache, trained_run, tmp_path):
    path, _ = cache
    n = len(CacheReader(path, features=False))
    png = tmp_path / "s.png"
    render = ["inspect", path, "--out", png, "--render"]
    line = assert_one_error_line(cli(CACHE_CLI, *render, "-999"), "wam-cache")
    assert line.endswith(f"sample -999 is out of range: the cache has {n} samples (0..{n - 1})"), line
    for text in ("1.5", "", "0x1", "1e1"):
        line = assert_one_error_line(cli(CACHE_CLI, *render, text), "wam-cache")
        assert f"unknown sample token '{text}'" in line and f"0..{n - 1}" in line, line
    line = assert_one_error_line(cli(CACHE_CLI, *render, "-1"), "wam-cache")  # no "last sample": 0..N-1
    assert line.endswith(f"sample -1 is out of range: the cache has {n} samples (0..{n - 1})"), line
    assert not png.exists()
    ok = cli(CACHE_CLI, *render, str(n - 1))
    assert ok.returncode == 0 and f"rendered sample {n - 1} (" in ok.stderr, ok.stderr
    # visualize --layers: more blocks than the checkpoint's encoder has is one line naming the range
    depth = load_checkpoint(trained_run / "checkpoints")["model"]
    depth = len({k.split(".")[3] for k in depth if k.startswith("encoder.backbone.blocks.")})
    base = ["visualize", "--checkpoint", trained_run, "--cache", path, "--out", tmp_path / "a.png", "--layers"]
    line = assert_one_error_line(cli(TRAIN_CLI, *base, str(depth + 1)), "wam-train")
    assert line.endswith(f"--layers {depth + 1}: the checkpoint's encoder has {depth} blocks; give 1..{depth}"), line
    for bad in ("0", "-1"):  # refused by the option itself, as a usage error naming it
        out = cli(TRAIN_CLI, *base, bad)
        assert out.returncode == 2 and "Traceback" not in out.stderr and "'--layers'" in out.stderr, out.stderr
    out = cli(TRAIN_CLI, "eval", "--checkpoint", trained_run, "--cache", path, "--batch-size", "0")
    assert out.returncode == 2 and "Traceback" not in out.stderr and "'--batch-size'" in out.stderr, out.stderr
    assert not (tmp_path / "a.png").exists()


def test_key_errors_print_their_message_without_quotes():
    # A library KeyError's str() is the repr of its message; the CLI prints the message itself.
    @click.group(cls=ErrorReportingGroup)
    def prog():
        pass

    @prog.command()
    def lookup():
        raise KeyError("/data/c.zarr: no split 'navmini' in the devkit")

    @prog.command()
    def wrong_type():
        raise TypeError("teacher option feature_dim must be an int, got str")

    r = CliRunner().invoke(prog, ["lookup"], prog_name="prog")
    assert r.exit_code == 2 and r.stderr == "prog: error: /data/c.zarr: no split 'navmini' in the devkit\n"
    r = CliRunner().invoke(prog, ["wrong-type"], prog_name="prog")
    assert r.exit_code == 2 and r.stderr == "prog: error: teacher option feature_dim must be an int, got str\n"


# ---- help and version ---------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("program, prog, command", [(CACHE_CLI, "wam-cache", "build"),
                                                    (TRAIN_CLI, "wam-train", "run")])
def test_dash_h_is_help_on_the_group_and_its_commands(program, prog, command):
    for args in ([], [command], ["inspect" if prog == "wam-cache" else "visualize"]):
        short, long = cli(program, *args, "-h"), cli(program, *args, "--help")
        assert short.returncode == 0 and short.stdout.startswith(f"Usage: {prog} {' '.join(args)}".rstrip()), short
        assert short.stdout == long.stdout
        assert "-h, --help" in short.stdout


def test_build_help_shows_the_modulo_unescaped():
    text = cli(CACHE_CLI, "build", "--help").stdout
    assert "k % num-shards == shard-index" in " ".join(text.split()) and "%%" not in text


def test_version_is_what_caches_and_checkpoints_record(cache, trained_run):
    path, _ = cache
    recorded = CacheReader(path, images=False, features=False).attrs[schema.ATTR_CODE_VERSION]
    out = cli(CACHE_CLI, "--version")
    assert out.returncode == 0 and out.stdout == f"wam-cache {recorded}\n", out
    ckpt = load_checkpoint(trained_run)
    out = cli(TRAIN_CLI, "--version")
    assert out.returncode == 0 and out.stdout == f"wam-train {code_version_string(ckpt['code_version'])}\n", out


# ---- Ctrl-C -------------------------------------------------------------------------------------------------


def _as_a_terminal_job() -> None:
    """In the child before exec: SIGINT at its default, as in a terminal's foreground job. A suite started in
    the background of a non-interactive shell (`cmd &`, as some CI runners do) passes SIGINT on ignored, and
    Python then installs no KeyboardInterrupt handler: Ctrl-C could not be tested at all."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(program: str, *args, env: dict[str, str] | None = None) -> subprocess.Popen:
    # Its own process group, so the SIGINT below reaches it and its workers as a terminal's Ctrl-C does.
    return subprocess.Popen([sys.executable, "-c", program, *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO, start_new_session=True,
                            env={**os.environ, **(env or {})}, preexec_fn=_as_a_terminal_job)


def _wait_for(proc: subprocess.Popen, found, what: str, deadline_s: float = 180.0):
    """Poll the file system until ``found()`` is truthy; fail if the process ends first or time runs out."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        hit = found()
        if hit:
            return hit
        if proc.poll() is not None:
            pytest.fail(f"the process ended (exit {proc.returncode}) before {what}: {proc.communicate()[1]}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"no {what} within {deadline_s} s")


def _stopped(pid: int) -> bool:
    """The process is stopped (state T in /proc/<pid>/stat, after the command name in parentheses)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat[stat.rindex(")") + 2] == "T"


def _interrupt(proc: subprocess.Popen) -> tuple[int, str]:
    os.killpg(proc.pid, signal.SIGINT)
    os.killpg(proc.pid, signal.SIGCONT)  # a process stopped at a fault point (wamcore.faults) goes on to handle it
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"still running 120 s after SIGINT: {proc.communicate()[1]}")
    assert "Traceback" not in err and "terminate called" not in err and "Aborted!" not in err, err
    lines = [line for line in err.splitlines() if "interrupted" in line]
    assert len(lines) == 1 and err.strip().splitlines()[-1] == lines[0], err
    return proc.returncode, lines[0]


@pytest.mark.slow
def test_ctrl_c_during_build_keeps_the_done_shards_and_the_rerun_resumes(demo_dataset, tmp_path):
    ds = demo_dataset
    out = tmp_path / "c.zarr"
    w, h = ds.image_size
    args = ["build", "--split", ds.train_split, "--data-root", ds.root, "--devkit-root", ds.devkit_root, "--out", out,
            "--teacher", "tiny", "--teacher-option", "feature_dim=32", "--frames-per-shard", "4", "--workers", "0",
            "--source-size", f"{w}x{h}"]
    # The build stops itself right after its second shard's done marker (wamcore.faults): Ctrl-C lands there.
    proc = _start(CACHE_CLI, *args, env={faults.ENV_VAR: "after_rename:*/_done/shard_*.json@2=stop"})
    _wait_for(proc, lambda: _stopped(proc.pid), "the build stopped after two shards")
    code, line = _interrupt(proc)
    assert code == 130
    done = len(list((out / schema.DONE_DIR).glob("*.json")))
    total = CacheWriter(out).num_shards
    assert line == (f"wam-cache: interrupted: {done}/{total} shards of {out} are done and kept; "
                    "run the same command again to resume"), line
    assert done == 2 < total
    again = cli(CACHE_CLI, *args)
    assert again.returncode == 0, again.stderr
    assert f"{done} already done, {total - done} to write" in again.stderr and "finalized" in again.stderr
    assert cli(CACHE_CLI, "verify", out).returncode == 0


@pytest.mark.slow
def test_ctrl_c_during_training_names_the_checkpoint_and_resume_continues(cache, tmp_path):
    path, test_logs = cache
    out = tmp_path / "run"
    settings = ["train.global_batch_size=1", "train.micro_batch_size=1", "train.log_every=1",
                "train.checkpoint_every=1", "train.keep_checkpoints=0", "data.num_workers=1",
                f"data.val_logs={json.dumps(test_logs)}", "train.max_steps=1000"]
    sets = [a for s in settings for a in ("--set", s)]
    proc = _start(TRAIN_CLI, "run", "--config", REPO / "configs/demo.yaml", "--cache", path, "--out", out,
                  "--quiet", *sets)
    _wait_for(proc, lambda: list_checkpoints(out / "checkpoints"), "a checkpoint")
    code, line = _interrupt(proc)
    assert code == 130
    ckpt_step, ckpt = list_checkpoints(out / "checkpoints")[-1]
    m = re.fullmatch(r"wam-train: interrupted: at step (\d+): latest checkpoint (\S+) \(step (\d+)\); "
                     r"continue with `wam-train run --resume --cache (\S+) --out (\S+)`", line)
    assert m, line
    assert int(m[1]) >= ckpt_step and m[2] == str(ckpt) and int(m[3]) == ckpt_step
    assert (m[4], m[5]) == (str(path), str(out))
    # The printed command continues from that checkpoint (here for one more step, read without a worker:
    # data.num_workers may change on --resume).
    resumed = cli(TRAIN_CLI, "run", "--resume", "--cache", m[4], "--out", m[5], "--quiet",
                  "--set", f"train.pause_after_step={ckpt_step + 1}", "--set", "data.num_workers=0")
    assert resumed.returncode == 0, resumed.stderr
    assert f"stopped at step {ckpt_step + 1}" in resumed.stderr
    assert list_checkpoints(out / "checkpoints")[-1][0] == ckpt_step + 1
