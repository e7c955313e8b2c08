"""Named crash points for fault-injection tests.

A process whose environment sets ``WAM_FAULT_POINT`` to ``PATTERN[@N][=ACTION]`` acts the N-th time (default:
the first) it reaches a point whose name matches the shell-style ``PATTERN``. ACTION ``kill`` (the default)
SIGKILLs it there: no cleanup, no atexit handlers, no flushed buffers, exactly as an OOM kill or a power cut
would leave it. ACTION ``stop`` SIGSTOPs it there (every thread), so a test can signal it at a known point of
its work and continue it (SIGINT, then SIGCONT: Ctrl-C right after a given shard is done). The tests use it
to kill a build or a training run before and after every rename of the files they write and check that a
resume gives the same bytes. Unset (everywhere outside those tests) a point costs one environment lookup.

Points are named ``<stage>:<path of the file written>``, e.g. ``before_rename:/data/c.zarr/manifest.json``
(stages: ``before_write``, ``before_rename``, ``after_rename``; see cache._io and latentwam.checkpoint), so
``before_rename:*/manifest.json`` or ``after_rename:*/_done/shard_*.json@2`` name one.
"""

from __future__ import annotations

import fnmatch
import os
import signal

ENV_VAR = "WAM_FAULT_POINT"
_hits: dict[str, int] = {}


def fault_point(name: str) -> None:
    """Kill this process here (or wait here) if ``WAM_FAULT_POINT`` asks for this point and this hit."""
    wanted = os.environ.get(ENV_VAR)
    if not wanted:
        return
    spec, _, action = wanted.partition("=")
    pattern, _, nth = spec.partition("@")
    if not fnmatch.fnmatchcase(name, pattern):
        return
    _hits[wanted] = _hits.get(wanted, 0) + 1
    if _hits[wanted] != (int(nth) if nth else 1):
        return
    if action in ("", "kill"):
        os.kill(os.getpid(), signal.SIGKILL)
    elif action == "stop":
        os.kill(os.getpid(), signal.SIGSTOP)  # signals sent meanwhile are handled once it is continued
    else:
        raise ValueError(f"{ENV_VAR}={wanted!r}: unknown action {action!r}; expected kill or stop")
