"""Shared CLI plumbing: a click group that turns library errors into one clear line and exit code 2, and
Ctrl-C into one line saying what was kept and how to go on, with exit code 130.

Library code raises typed errors rooted in builtins (ValueError, OSError, LookupError, TypeError,
RuntimeError); users see ``<prog>: error: <message>`` instead of a traceback. click's own control flow
(``--help`` exits, usage errors) passes through untouched: ``click.exceptions.Exit`` is a RuntimeError
subclass in click 8.2+.

An interrupted long command (build, training) raises a KeyboardInterrupt subclass whose ``str()`` says what
was saved and how to resume; a plain KeyboardInterrupt prints ``<prog>: interrupted``. Either way the exit
code is 130 (128 + SIGINT), as a shell reports a process ended by Ctrl-C.
"""

from __future__ import annotations

import sys
from typing import Any

import click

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


class ErrorReportingGroup(click.Group):
    """The group of a CLI: ``-h``/``--help`` on every command, ``--version``, and the error boundary."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs["context_settings"] = {**CONTEXT_SETTINGS, **(kwargs.get("context_settings") or {})}
        super().__init__(*args, **kwargs)
        self.params.append(click.Option(
            ["--version"], is_flag=True, expose_value=False, is_eager=True, callback=_print_version,
            help="Print the code version (the one recorded in caches and checkpoints) and exit."))

    def invoke(self, ctx: click.Context) -> Any:
        prog = ctx.info_name or self.name
        try:
            return super().invoke(ctx)
        except _LIBRARY_ERRORS as exc:
            if isinstance(exc, (click.ClickException, click.exceptions.Exit, click.exceptions.Abort)):
                raise
            click.echo(f"{prog}: error: {error_message(exc)}", err=True)
            sys.exit(2)
        except KeyboardInterrupt as exc:
            if sys.stderr.isatty():
                click.echo("", err=True)  # after the terminal's "^C" and a progress bar's open line
            click.echo(f"{prog}: interrupted" + (f": {exc}" if str(exc) else ""), err=True)
            sys.exit(INTERRUPTED_EXIT_CODE)
