"""The error boundary: one root error per package, each error also the builtin its callers catch (a bad value
a ValueError, a failing disk an OSError and not a ValueError), and both CLIs turn every package root into one
line and exit code 2; what a user names that a command cannot use is refused the same way.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from cache.errors import (CacheDamagedError, CacheError, CacheNotFoundError, CacheStorageError, CacheValueError,
                          CacheWriteError, SampleNotFoundError)
from cache.reader import CacheReader
from demoworld.errors import DemoDataError
from latentwam.errors import LatentWAMError
from navsim_agent.errors import AgentError
from navsim_io.errors import NavsimInputError
from pipeline.cli import main as cache_cli
from pipeline.errors import PipelineError
from pipeline.teachers.base import TeacherError
from test_cache_format import finished_store
from wamcore.cli import ErrorReportingGroup

REPO = Path(__file__).resolve().parents[1]
ROOTS = {"cache": CacheError, "pipeline": PipelineError, "latentwam": LatentWAMError, "navsim_io": NavsimInputError,
         "demoworld": DemoDataError, "navsim_agent": AgentError}


def _error_classes(package: str) -> list[type[BaseException]]:
    """Every exception class defined at module level in ``package`` (KeyboardInterrupt subclasses, which
    report an interruption and not an error, and private helpers left out)."""
    found = []
    for f in sorted((REPO / package).rglob("*.py")):
        module = ".".join(f.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__")
        names = [n.name for n in ast.parse(f.read_text()).body if isinstance(n, ast.ClassDef)
                 and not n.name.startswith("_")]
        if not names:
            continue
        mod = importlib.import_module(module)
        for name in names:
            cls = getattr(mod, name)
            if (isinstance(cls, type) and issubclass(cls, BaseException) and cls.__module__ == module
                    and not issubclass(cls, KeyboardInterrupt)):
                found.append(cls)
    return found


@pytest.mark.parametrize("package", sorted(ROOTS))
def test_every_error_of_a_package_derives_from_its_root(package):
    classes = _error_classes(package)
    assert ROOTS[package] in classes
    stray = [f"{c.__module__}.{c.__qualname__}" for c in classes if not issubclass(c, ROOTS[package])]
    assert stray == []


def test_each_error_is_also_the_builtin_its_callers_catch():
    assert issubclass(TeacherError, PipelineError) and issubclass(TeacherError, ValueError)
    assert issubclass(LatentWAMError, ValueError)
    from latentwam.errors import TrainingError

    assert issubclass(TrainingError, LatentWAMError) and issubclass(TrainingError, RuntimeError)
    # The cache: a bad value is a ValueError, a failing disk an OSError and not a ValueError.
    for storage in (CacheStorageError, CacheDamagedError, CacheWriteError):
        assert issubclass(storage, CacheError) and issubclass(storage, OSError), storage
        assert not issubclass(storage, ValueError), storage
    assert issubclass(CacheValueError, ValueError) and not issubclass(CacheValueError, OSError)
    assert issubclass(SampleNotFoundError, LookupError) and issubclass(SampleNotFoundError, ValueError)
    assert issubclass(CacheNotFoundError, FileNotFoundError)
    assert not issubclass(CacheError, (ValueError, OSError))  # the root of both kinds


@pytest.mark.parametrize("module", ["pipeline.cli", "latentwam.cli"])
def test_each_cli_names_the_roots_of_the_packages_it_runs(module):
    group = importlib.import_module(module).main
    assert isinstance(group, ErrorReportingGroup)
    roots = {"pipeline.cli": ("cache.errors.CacheError", "pipeline.errors.PipelineError"),
             "latentwam.cli": ("cache.errors.CacheError", "latentwam.errors.LatentWAMError")}[module]
    assert set(roots) <= group.package_errors
    for name in group.package_errors:  # each name is a class that exists, an exception, where it says
        mod, _, cls = name.rpartition(".")
        assert issubclass(getattr(importlib.import_module(mod), cls), Exception), name


def test_a_package_root_that_is_no_builtin_is_one_line_and_exit_code_2():
    """A bare CacheError (the root, neither a ValueError nor an OSError) gets the same one line as any other."""

    @click.group(cls=ErrorReportingGroup, package_errors=("cache.errors.CacheError",))
    def prog() -> None:
        pass

    @prog.command("go")
    def go() -> None:
        raise CacheError("the store is wrong", path="/data/c.zarr")

    @prog.command("bug")
    def bug() -> None:
        raise ZeroDivisionError("a bug")  # not a library error: a traceback, as before

    r = CliRunner().invoke(prog, ["go"], prog_name="prog")
    assert r.exit_code == 2 and r.stderr == "prog: error: /data/c.zarr: the store is wrong\n", r.stderr
    r = CliRunner().invoke(prog, ["bug"], prog_name="prog")
    assert isinstance(r.exception, ZeroDivisionError)


# ---- what a user names ----------------------------------------------------------------------------------------
@pytest.fixture()
def store(tmp_path):
    return finished_store(tmp_path / "c.zarr")[0]


def test_render_refuses_a_negative_index_with_the_range_message(store, tmp_path):
    """`inspect --render -1` rendered the last sample while the range error says 0..N-1: a negative index is
    refused with that same message (a token that looks like one is still that token)."""
    n = len(CacheReader(store))
    png = tmp_path / "s.png"
    for text in ("-1", "-2", f"-{n}", f"{n}"):
        r = CliRunner().invoke(cache_cli, ["inspect", str(store), "--render", text, "--out", str(png)],
                               prog_name="wam-cache")
        assert r.exit_code == 2, (r.exit_code, r.output, r.exception)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0] == (f"wam-cache: error: {store}: sample {text} is out of range: the "
                                                f"cache has {n} samples (0..{n - 1})"), r.stderr
    assert not png.exists()
    r = CliRunner().invoke(cache_cli, ["inspect", str(store), "--render", str(n - 1), "--out", str(png)],
                           prog_name="wam-cache")
    assert r.exit_code == 0 and f"rendered sample {n - 1} (" in r.stderr, r.output
