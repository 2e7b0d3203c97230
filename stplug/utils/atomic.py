"""Atomic writes: a file or a whole folder appears complete or not at all.

A file is written to a temporary sibling, flushed to disk and renamed over its
target; a folder is filled in a temporary sibling and swapped in by renames, so
an interrupted write never leaves a half-written result and never loses what
was there before.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def fsync_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` and flush it to disk (not atomic by itself)."""
    with open(path, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())


def write_file_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file (``.NAME.tmp-PID-T``, so that a killed writer's
    temporary is told from a running one's: recover_folder) and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        fsync_write(tmp, data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _token_parts(name: str, prefix: str) -> tuple[int | None, str]:
    """'.a.tmp-123-abcd' -> (123, 'abcd'); a name without a pid (older stplug) -> (None, token)."""
    rest = name[len(prefix) :]
    pid, _, token = rest.partition("-")
    return (int(pid), token) if token and pid.isdigit() else (None, rest)


def recover_folder(path: str | os.PathLike[str]) -> list[str]:
    """Finish or roll back a folder swap that a killed process left half done; remove stale temporaries
    (of a folder, or of a file that write_file_atomic was writing). A swap or write that a running process
    is in the middle of is left to it.

    A swap renames ``path`` to ``.NAME.old-T`` and then ``.NAME.tmp-PID-T`` to ``path``. Found
    with ``path`` missing: a complete ``tmp`` of the same token is moved into place (the swap is
    finished), else the old copy is moved back (rolled back). Old copies next to a present ``path``
    and temporaries of processes that no longer run are removed. Returns what was done, one line each.
    """
    path = Path(path)
    parent = path.parent
    if not parent.is_dir():
        return []
    done: list[str] = []
    tmp_prefix, old_prefix = f".{path.name}.tmp-", f".{path.name}.old-"
    temporaries = {}
    olds = []
    live: set[str] = set()  # tokens of swaps another running process is in the middle of: not ours to touch
    for entry in parent.iterdir():
        if entry.name.startswith(tmp_prefix):
            pid, token = _token_parts(entry.name, tmp_prefix)
            if pid is None or not _pid_alive(pid) or pid == os.getpid():
                temporaries[token] = entry
            else:
                live.add(token)
        elif entry.name.startswith(old_prefix):
            olds.append(entry)
    olds = [old for old in olds if old.name[len(old_prefix) :] not in live]
    if not path.exists() and olds:
        newest = max(olds, key=lambda p: p.stat().st_mtime_ns)
        token = newest.name[len(old_prefix) :]
        finished = temporaries.pop(token, None)
        if finished is not None:
            os.rename(finished, path)
            done.append(f"finished the interrupted save of {path} (from {finished.name})")
        else:
            os.rename(newest, path)
            olds.remove(newest)
            done.append(f"restored {path} from {newest.name} (an interrupted save)")
    for old in olds:
        if old.exists():
            shutil.rmtree(old, ignore_errors=True)
            done.append(f"removed the stale copy {old.name}")
    for tmp in temporaries.values():
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        done.append(f"removed the stale temporary {tmp.name}")
    return done


def leftover_of(entry: str) -> str | None:
    """The NAME whose save left the entry ``entry`` (``.NAME.tmp-*`` or ``.NAME.old-*``), else None."""
    if not entry.startswith("."):
        return None
    for kind in (".tmp-", ".old-"):
        name, sep, _ = entry[1:].rpartition(kind)
        if sep and name:
            return name
    return None


def leftover_names(folder: str | os.PathLike[str]) -> set[str]:
    """The NAMEs of ``folder``'s entries that a save left behind (``.NAME.tmp-*``, ``.NAME.old-*``)."""
    folder = Path(folder)
    if not folder.is_dir():
        return set()
    return {name for entry in folder.iterdir() if (name := leftover_of(entry.name)) is not None}


def recover_outputs(folder: str | os.PathLike[str], names: set[str] | None = None) -> list[str]:
    """recover_folder for every entry of ``folder`` that a killed save left (of ``names`` only, when given):
    what a killed process left is finished, rolled back or removed; a running process's is left alone.
    Returns what was done, one line each."""
    folder = Path(folder)
    done: list[str] = []
    for name in sorted(leftover_names(folder)):
        if names is None or name in names:
            done += recover_folder(folder / name)
    return done


@contextmanager
def atomic_folder(path: str | os.PathLike[str], allowed: set[str]) -> Iterator[Path]:
    """Yield a fresh temporary folder that replaces ``path`` when the block succeeds.

    An existing ``path`` is replaced only if it holds nothing but ``allowed``
    names (an earlier save), so unrelated files are never deleted. What an
    earlier, killed save left is recovered first (``recover_folder``). If the
    second rename fails, the old folder is put back before the error propagates.
    """
    path = Path(path)
    recover_folder(path)
    if path.exists():
        if not path.is_dir():
            raise FileExistsError(f"{path} exists and is not a folder")
        foreign = sorted(p.name for p in path.iterdir() if p.name not in allowed)
        if foreign:
            raise FileExistsError(f"{path} holds other files ({foreign[:5]}); refusing to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex[:8]
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{token}")
    tmp.mkdir()
    try:
        yield tmp
        if path.exists():
            old = path.with_name(f".{path.name}.old-{token}")
            os.rename(path, old)
            try:
                os.rename(tmp, path)
            except BaseException:
                os.rename(old, path)  # roll back: the previous folder stays where it was
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
