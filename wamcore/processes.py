"""Worker processes that die with the process that started them, and whether a process is still alive.

A worker pool's processes (the build's decode pool, the trainer's DataLoader workers) block on a queue from
their parent. When the parent is killed (SIGKILL, the OOM killer, a scheduler's time limit) nothing closes
that queue, so without help they live on, holding the parent's stdout/stderr and their memory.

``die_with_parent(owner_pid)``, called in the worker as it starts, ties it to the process that made the pool
(the owner) in two ways:

* ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` (Linux): the kernel kills the worker when its parent exits. With the
  spawn start method the parent is the owner. Right after the call the parent is checked: one that died
  before it sends no signal.
* A watcher thread that waits for the owner's exit (a pidfd on Linux >= 5.3: no polling; elsewhere a check
  once a second) and then kills the worker. This is what the forkserver start method needs: there the parent
  is the forkserver, and the forkserver exits only when every holder of its "alive" pipe has closed it; each
  worker holds a copy (multiprocessing passes it to every child), so without the watcher the workers wait
  for the forkserver and the forkserver for the workers, for ever. Once the workers are gone it exits too,
  and so does multiprocessing's resource tracker.

``pid_alive`` is also what the leftover cleanups of caches and checkpoints use to tell a temp file whose
writer is still running from one a killed process left behind.
"""

from __future__ import annotations

import ctypes
import os
import select
import signal
import socket
import sys
import threading
import time

PR_SET_PDEATHSIG = 1
"""prctl option (linux/prctl.h): the signal the kernel sends this process when its parent thread exits."""
OWNER_POLL_S = 1.0
"""How often the watcher checks the owner where no pidfd is available."""


def die_with_parent(owner_pid: int) -> None:
    """Call in a worker process as it starts: kill it when its parent or ``owner_pid`` (the process that made
    the pool) exits; at once when either is already gone. See the module doc."""
    if sys.platform.startswith("linux"):
        parent = os.getppid()
        libc = ctypes.CDLL(None, use_errno=True)
        armed = libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
        # A parent that died between fork and prctl sends no signal: the worker was re-parented already.
        if armed and os.getppid() != parent:
            os.kill(os.getpid(), signal.SIGKILL)
    if not pid_alive(owner_pid):
        os.kill(os.getpid(), signal.SIGKILL)
    threading.Thread(target=_watch_owner, args=(owner_pid,), name="die-with-owner", daemon=True).start()


def _watch_owner(owner_pid: int) -> None:
    """Block until process ``owner_pid`` exits, then SIGKILL this process."""
    fd = None
    try:
        fd = os.pidfd_open(owner_pid)  # readable once the process has exited (a zombie included)
    except (AttributeError, OSError):  # no pidfd here (not Linux, kernel < 5.3, or the owner is gone)
        pass
    if fd is not None:
        select.select([fd], [], [])
    else:
        while pid_alive(owner_pid):
            time.sleep(OWNER_POLL_S)
    os.kill(os.getpid(), signal.SIGKILL)


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine and has not exited (a zombie, dead but not yet reaped
    by its parent, counts as exited)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process: it exists
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            # "pid (comm) state ...": comm may hold spaces and parentheses, the state follows the last ")"
            state = f.read().rsplit(b")", 1)[1].split()[0]
        return state not in (b"Z", b"X")
    except (OSError, IndexError):
        return True  # no /proc (macOS): os.kill said it exists


def this_host() -> str:
    """This machine's name, as temp-file owner tags record it (see ``owner_tag``)."""
    return socket.gethostname()


def owner_tag() -> str:
    """``<pid>@<host>`` of this process: put into temp-file names so a cleanup can tell whether the writer
    still runs (``owner_alive``)."""
    return f"{os.getpid()}@{this_host()}"


def owner_alive(pid: int, host: str) -> bool | None:
    """Whether the writer ``pid@host`` of a temp file still runs: True/False on this host, None (unknown)
    for a process of another host (a shared file system)."""
    if host != this_host():
        return None
    return pid_alive(pid)

