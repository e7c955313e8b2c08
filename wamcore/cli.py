"""Shared CLI plumbing: a click group that turns library errors into one clear line and exit code 2, and
Ctrl-C into one line saying what was kept and how to go on, with exit code 130.

Library code raises typed errors rooted in builtins (ValueError, OSError, LookupError, TypeError,
RuntimeError) and, per package, in one root error, which a CLI names in ``package_errors``
(``"cache.errors.CacheError"``, ``"latentwam.errors.LatentWAMError"``, ...: by name, so that ``--help``
imports none of the packages); users see ``<prog>: error: <message>`` instead of a traceback. click's own
control flow (``--help`` exits, usage errors) passes through untouched: ``click.exceptions.Exit`` is a
RuntimeError subclass in click 8.2+.

An interrupted long command (build, training) raises a KeyboardInterrupt subclass whose ``str()`` says what
was saved and how to resume; a plain KeyboardInterrupt prints ``<prog>: interrupted``. Either way the exit
code is 130 (128 + SIGINT), as a shell reports a process ended by Ctrl-C.
"""

from __future__ import annotations

import sys
from typing import Any

import click

from wamcore.logs import setup_logging
from wamcore.version import code_version_string

# -h beside --help on the group and, inherited through click's context, on every sub-command.
CONTEXT_SETTINGS = {"help_option_names": ["-h", "--help"]}

INTERRUPTED_EXIT_CODE = 130

_LIBRARY_ERRORS = (ValueError, OSError, LookupError, TypeError, RuntimeError)


def error_message(exc: BaseException) -> str:
    """The message of a library error: a KeyError's own text without the quotes its str() adds."""
    if isinstance(exc, KeyError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
        return exc.args[0]
    return str(exc) or type(exc).__name__


def _print_version(ctx: click.Context, _param: click.Parameter, value: bool) -> None:
    if not value or ctx.resilient_parsing:
        return
    # The same string a cache records (code_version) and a checkpoint's code_version gives.
    click.echo(f"{ctx.find_root().info_name} {code_version_string()}")
    ctx.exit(0)


def _verbosity_option(level: str, flags: list[str], help_text: str) -> click.Option:
    """``--quiet`` / ``--verbose``: set at parse time, so they act wherever they stand (before or after the
    sub-command's name)."""
    def callback(ctx: click.Context, _param: click.Parameter, value: bool) -> None:
        if value and not ctx.resilient_parsing:
            setup_logging(ctx.find_root().info_name or "", level)

    return click.Option(flags, is_flag=True, expose_value=False, callback=callback, help=help_text)


def verbosity_options() -> list[click.Option]:
    return [_verbosity_option("quiet", ["-q", "--quiet"], "Print warnings and errors only (no info lines)."),
            _verbosity_option("verbose", ["-v", "--verbose"], "Print debug lines too.")]


class ErrorReportingGroup(click.Group):
    """The group of a CLI: ``-h``/``--help`` on every command, ``--version``, ``--quiet`` / ``--verbose``
    (on the group and on every sub-command; wamcore.logs), and the error boundary."""

    def __init__(self, *args: Any, package_errors: tuple[str, ...] = (), **kwargs: Any) -> None:
        kwargs["context_settings"] = {**CONTEXT_SETTINGS, **(kwargs.get("context_settings") or {})}
        super().__init__(*args, **kwargs)
        self.package_errors = frozenset(package_errors)  # "module.Class" of each package's root error
        self.params.append(click.Option(
            ["--version"], is_flag=True, expose_value=False, is_eager=True, callback=_print_version,
            help="Print the code version (the one recorded in caches and checkpoints) and exit."))
        self.params.extend(verbosity_options())

    def add_command(self, cmd: click.Command, name: str | None = None) -> None:
        # A command with a --quiet of its own (``wam-train run``: no progress bar) keeps it, and sets the
        # verbosity itself.
        taken = {opt for p in cmd.params for opt in getattr(p, "opts", [])}
        cmd.params.extend(o for o in verbosity_options() if not taken & set(o.opts))
        super().add_command(cmd, name)

    def make_context(self, info_name: str | None, args: list[str], parent: click.Context | None = None,
                     **extra: Any) -> click.Context:
        setup_logging(info_name or self.name or "")  # before any option callback: info lines by default
        return super().make_context(info_name, args, parent, **extra)

    def is_library_error(self, exc: BaseException) -> bool:
        """An error the user can act on (one line, exit code 2): one of the builtins library errors are
        rooted in, or an error deriving from a package root in ``package_errors``; click's own flow is not."""
        if isinstance(exc, (click.ClickException, click.exceptions.Exit, click.exceptions.Abort)):
            return False
        return isinstance(exc, _LIBRARY_ERRORS) or any(
            f"{cls.__module__}.{cls.__qualname__}" in self.package_errors for cls in type(exc).__mro__)

    def invoke(self, ctx: click.Context) -> Any:
        prog = ctx.info_name or self.name
        try:
            return super().invoke(ctx)
        except Exception as exc:
            if not self.is_library_error(exc):
                raise
            click.echo(f"{prog}: error: {error_message(exc)}", err=True)
            sys.exit(2)
        except KeyboardInterrupt as exc:
            if sys.stderr.isatty():
                click.echo("", err=True)  # after the terminal's "^C" and a progress bar's open line
            click.echo(f"{prog}: interrupted" + (f": {exc}" if str(exc) else ""), err=True)
            sys.exit(INTERRUPTED_EXIT_CODE)
