"""What a pickle refers to, read from its opcodes without running any of it.

A pickle names the classes and functions it needs by ``module.name`` (its GLOBAL and STACK_GLOBAL opcodes);
unpickling imports and calls them, which is how a crafted file runs code (``os.system`` via ``__reduce__``).
``torch.load(weights_only=True)`` refuses every global but tensors, containers and plain values, and says so
in several lines that end by advising to load the file unsafely. :func:`weights_only_refusal` turns such a
refusal into one line naming the globals the file refers to, found here by scanning its opcodes (nothing is
imported or called), and never suggests the unsafe load.
"""

from __future__ import annotations

import io
import pickle
import pickletools
import re
import zipfile
from pathlib import Path
from typing import IO, Any, Iterable, TypeVar

T = TypeVar("T")

# Pickles at the start of a file of torch's legacy (non-zip) format: magic number, protocol, system info,
# the object itself and its storage keys; raw storage bytes follow.
_LEGACY_PICKLES = 5
_GLOBAL_IN_MESSAGE = re.compile(r"GLOBAL ([\w.]+)")


def _opcode_arg(arg: object, kind: type[T]) -> T:
    """A pickle opcode's argument, which pickletools decodes to a str or an int by the opcode's definition."""
    if not isinstance(arg, kind):
        raise ValueError(f"pickle opcode argument {arg!r} is not a {kind.__name__}")
    return arg


def pickle_globals(data: bytes | IO[bytes]) -> list[tuple[str, str]]:
    """All (module, name) global references in a pickle (bytes, or a stream positioned at its start, which
    is left just after its STOP), from its opcodes (GLOBAL and STACK_GLOBAL)."""
    out: list[tuple[str, str]] = []
    strings: list[str] = []  # recent string pushes, for STACK_GLOBAL's two operands
    memo: dict[int, Any] = {}
    last: Any = None
    for op, arg, _ in pickletools.genops(data):
        if op.name == "GLOBAL":
            module, name = _opcode_arg(arg, str).split(" ", 1)
            out.append((module, name))
        elif op.name in ("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE"):
            strings.append(_opcode_arg(arg, str))
            last = arg
            continue
        elif op.name == "MEMOIZE":
            memo[len(memo)] = last
            continue
        elif op.name in ("BINPUT", "LONG_BINPUT", "PUT"):
            memo[_opcode_arg(arg, int)] = last
            continue
        elif op.name in ("BINGET", "LONG_BINGET", "GET"):
            value = memo.get(_opcode_arg(arg, int))
            if isinstance(value, str):
                strings.append(value)
                last = value
                continue
        elif op.name == "STACK_GLOBAL":
            out.append((strings[-2], strings[-1]))
        last = None
    return out


def torch_file_globals(path: str | Path) -> list[str]:
    """``module.name`` of every global the pickles of a ``torch.save`` file refer to (its zip archive's
    ``.pkl`` members, or the leading pickles of the legacy format), each once in order of appearance; what
    cannot be scanned (not a pickle, truncated) is left out."""
    found: list[str] = []

    def scan(stream: io.BytesIO, count: int) -> None:
        for _ in range(count):
            if stream.tell() >= len(stream.getbuffer()):
                return
            try:
                refs = pickle_globals(stream)
            except Exception:
                return
            found.extend(f"{m}.{n}" for m, n in refs)

    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as z:
                for member in z.namelist():
                    if member.endswith(".pkl"):
                        scan(io.BytesIO(z.read(member)), 1)
        else:
            scan(io.BytesIO(Path(path).read_bytes()), _LEGACY_PICKLES)
    except (OSError, zipfile.BadZipFile):
        pass
    return list(dict.fromkeys(found))


def torch_allowed_globals(extra: Iterable[Any] = ()) -> set[str]:
    """``module.name`` of what ``torch.load(weights_only=True)`` accepts by default, and of ``extra`` (the
    objects a caller passes to ``torch.serialization.safe_globals``)."""
    allowed = {f"{getattr(o, '__module__', '')}.{getattr(o, '__qualname__', getattr(o, '__name__', ''))}"
               for o in extra}
    try:
        import torch._weights_only_unpickler as wou

        allowed.update(wou._get_allowed_globals())
    except (ImportError, AttributeError):  # another torch: the refused names then come from its message
        pass
    return allowed


def weights_only_refusal(path: str | Path, exc: BaseException, extra_allowed: Iterable[Any] = ()) -> str | None:
    """One line saying that the torch file ``path`` holds objects other than tensors, which may run code when
    loaded, naming the globals it refers to, when ``exc`` is ``torch.load(weights_only=True)``'s refusal of
    it; None for any other error (a truncated or foreign file). Nothing of the file is run to find them."""
    if not (isinstance(exc, pickle.UnpicklingError) and "weights only load failed" in str(exc).lower()):
        return None
    allowed = torch_allowed_globals(extra_allowed)
    names = [g for g in torch_file_globals(path) if g not in allowed]
    names = names or list(dict.fromkeys(_GLOBAL_IN_MESSAGE.findall(str(exc))))
    what = f" ({', '.join(names[:5])}{', ...' if len(names) > 5 else ''})" if names else ""
    return (f"the file holds objects other than tensors{what}, which may run code when loaded; it was not "
            "loaded and nothing in it ran")
