"""Writing results: claimed, atomic output folders and plain-data JSON.

An output folder is built inside a *claim* beside its target, ``.NAME.qfi-claim/``, and moved
into place only when everything in it is written, so a failed or interrupted run leaves nothing
half-written. The claim is made with one ``mkdir`` (atomic and exclusive), so a second run that
asks for the same folder while the first one works fails at once; it records the process that
holds it, so the claim of a run that was killed can be told from a live one.

Nothing a run did not create is removed or replaced: the final move refuses to replace an
existing path (Linux ``renameat2(RENAME_NOREPLACE)``; elsewhere an exclusive ``mkdir`` of the
target followed by a rename onto that empty folder, which fails if anything appeared in it).
With ``force=True`` only the folder that existed when the run started is replaced (it is
recognised by its inode), and it is swapped out in one step (``RENAME_EXCHANGE``) or moved into
the claim first, so no ``.old`` folder is ever left beside it. SIGINT and SIGTERM are held while
the claim is made, committed or removed, so a signal never leaves a part of it behind.
"""

from __future__ import annotations

import errno
import json
import math
import os
import shutil
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import InputError, option

__all__ = ["Claim", "atomic_dir", "check_target", "claimed", "jsonable", "write_json"]

_SUFFIX = ".qfi-claim"
_OWNER = "owner"
_WORK = "out"
_RENAME_NOREPLACE = 1
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100

#: the claims this process holds, by absolute target path
_HELD: dict[Path, Claim] = {}


def jsonable(obj: Any) -> Any:
    """Plain JSON data: numpy to lists and numbers, non-finite floats to "inf"/"-inf"/null."""
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):  # numpy array or scalar
        return jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    return obj


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(jsonable(data), indent=1, allow_nan=False) + "\n", encoding="utf-8")


# --- the claim ------------------------------------------------------------------------------------
@dataclass
class Claim:
    """An output folder this process is writing: ``work`` becomes ``target`` on :meth:`commit`."""

    target: Path
    folder: Path
    replaces: tuple[int, int] | None
    created: list[Path] = field(default_factory=list)
    committed: bool = False
    shown: str = ""  # the target as the user wrote it (for messages)

    @property
    def work(self) -> Path:
        return self.folder / _WORK

    def commit(self) -> None:
        """Move ``work`` to ``target``; replace only the folder ``force`` was given for."""
        with _signals_held():
            try:
                if self.replaces is None:
                    _move_noreplace(self.work, self.target)
                else:
                    _replace(self.work, self.target, self.replaces, self.folder)
            except FileExistsError:
                raise InputError(
                    f"output folder {self.shown or self.target} appeared while this run was writing it; it was "
                    f"left as it is and nothing was written; choose another {option('out')}"
                ) from None
            self.committed = True
            shutil.rmtree(self.folder, ignore_errors=True)

    def release(self) -> None:
        """Remove the claim (and the work in it) and the parent folders it made, if still empty."""
        with _signals_held():
            shutil.rmtree(self.folder, ignore_errors=True)
            if not self.committed:
                for folder in self.created:  # innermost first
                    try:
                        folder.rmdir()
                    except OSError:
                        break


def _claim_folder(target: Path) -> Path:
    return target.parent / f".{target.name}{_SUFFIX}"


def _owner(folder: Path) -> int | None:
    """The process id recorded in a claim, or None while it is being written."""
    try:
        return int((folder / _OWNER).read_text(encoding="ascii").strip())
    except (OSError, ValueError):
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _busy(target: Path, folder: Path, force: bool, *, remove: bool) -> None:
    """Raise for a claim of ``target`` another run holds, or a dead run's without ``force``
    (with ``force`` and ``remove``, a dead run's claim is removed)."""
    pid = _owner(folder)
    if pid is None or _alive(pid):
        who = "another run" if pid is None else f"another run (process {pid})"
        raise InputError(
            f"output folder {target} is being written by {who}; wait for it to finish or choose "
            f"another {option('out')}"
        )
    if not force:
        raise InputError(
            f"{folder} is left from an interrupted run (process {pid}); remove it or pass "
            f"{option('force', True)}"
        )
    if remove:
        shutil.rmtree(folder, ignore_errors=True)


def _absolute(target: str | Path) -> Path:
    path = Path(target)
    absolute = Path(os.path.abspath(path))
    if not absolute.name:
        raise InputError(f"output {target} is the root folder; choose another {option('out')}")
    return absolute


def check_target(target: str | Path, *, force: bool = False) -> Path:
    """Refuse an output folder that exists (unless ``force``), is not a folder, is the current
    folder or one that holds it, or is being written by another run; call it before work."""
    path = Path(target)
    absolute = _absolute(path)
    if path.exists() and not path.is_dir():
        raise InputError(
            f"output {path} exists and is not a folder; choose another {option('out')}"
        )
    cwd = Path(os.path.abspath(os.getcwd()))
    if path.exists() and (absolute == cwd or absolute in cwd.parents):
        raise InputError(
            f"output folder {path} is the current folder or holds it; it is never replaced; "
            f"choose a new {option('out')}"
        )
    if path.exists() and not force:
        raise InputError(
            f"output folder {path} already exists; pass {option('force', True)} to replace it"
        )
    folder = _claim_folder(absolute)
    if absolute not in _HELD and folder.exists():
        _busy(path, folder, force, remove=False)
    return path


def _make_claim(target: str | Path, force: bool) -> Claim:
    path = check_target(target, force=force)
    absolute = _absolute(path)
    folder = _claim_folder(absolute)
    created = [p for p in (absolute.parent, *absolute.parent.parents) if not p.exists()]
    with _signals_held():
        try:
            absolute.parent.mkdir(parents=True, exist_ok=True)
            try:
                folder.mkdir()
            except FileExistsError:
                _busy(path, folder, force, remove=True)
                folder.mkdir()
            (folder / _OWNER).write_text(f"{os.getpid()}\n", encoding="ascii")
            (folder / _WORK).mkdir()
        except FileExistsError:
            raise InputError(
                f"output folder {path} is being written by another run; wait for it to finish or "
                f"choose another {option('out')}"
            ) from None
        except OSError as exc:
            raise InputError(f"cannot create output folder {path}: {exc.strerror}") from None
    replaces = None
    if force and absolute.exists():
        st = absolute.stat()
        replaces = (st.st_dev, st.st_ino)
    return Claim(absolute, folder, replaces, created, shown=str(target))


@contextmanager
def claimed(target: str | Path, *, force: bool = False) -> Iterator[Claim]:
    """Claim the output folder ``target`` for the block (a second run for it fails at once).

    :func:`atomic_dir` inside the block writes through this claim. The claim is removed when the
    block ends, by an error or a signal too; what it committed stays.
    """
    claim = _make_claim(target, force)
    _HELD[claim.target] = claim
    try:
        yield claim
    finally:
        _HELD.pop(claim.target, None)
        claim.release()


@contextmanager
def atomic_dir(target: str | Path, *, force: bool = False) -> Iterator[Path]:
    """Yield a fresh folder that becomes ``target`` when the block succeeds.

    Raises InputError before any work when ``target`` exists and ``force`` is False, when it
    exists and is not a folder, or when another run is writing it; and at the end, when a folder
    ``target`` appeared meanwhile (it is left untouched). Within :func:`claimed` it writes through
    that claim.
    """
    held = _HELD.get(_absolute(target))
    if held is not None and not held.committed:
        shutil.rmtree(held.work, ignore_errors=True)
        held.work.mkdir()
        yield held.work
        held.commit()
        return
    with claimed(target, force=force) as claim:
        yield claim.work
        claim.commit()


# --- moves that never replace what they were not asked to ----------------------------------------
@contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM (delivered when the block ends) in the main thread."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(
        signal, "pthread_sigmask"
    ):
        yield
        return
    held = {signal.SIGINT, signal.SIGTERM}
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _renameat2(src: Path, dst: Path, flags: int) -> bool:
    """``renameat2(src, dst, flags)``; False when the system or the file system lacks it."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        call = libc.renameat2
    except (OSError, AttributeError):
        return False
    call.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if call(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), flags) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    if err == errno.EEXIST:
        raise FileExistsError(err, os.strerror(err), str(dst))
    raise OSError(err, os.strerror(err), str(dst))


def _move_noreplace(src: Path, dst: Path) -> None:
    """Rename the folder ``src`` to ``dst``; FileExistsError when ``dst`` exists."""
    if _renameat2(src, dst, _RENAME_NOREPLACE):
        return
    os.mkdir(dst)  # FileExistsError if anything is there; then an empty folder of this run
    try:
        os.rename(src, dst)  # replaces only an empty folder: fails if anything appeared in it
    except OSError:
        raise FileExistsError(errno.EEXIST, "appeared while writing", str(dst)) from None


def _replace(src: Path, dst: Path, inode: tuple[int, int], scratch: Path) -> None:
    """Put ``src`` in place of the folder ``dst`` had when the run started (``inode``)."""
    try:
        st = os.lstat(dst)
    except FileNotFoundError:
        _move_noreplace(src, dst)
        return
    if (st.st_dev, st.st_ino) != inode:
        raise FileExistsError(errno.EEXIST, "replaced while writing", str(dst))
    if _renameat2(src, dst, _RENAME_EXCHANGE):
        return  # the previous folder is now at src, inside the claim, removed with it
    previous = scratch / "previous"
    os.rename(dst, previous)
    try:
        _move_noreplace(src, dst)
    except FileExistsError:
        os.rename(previous, dst)  # what appeared meanwhile is kept; the old folder goes back
        raise
