"""Atomic output: files written under a temporary name in the same folder, then renamed; result folders
built in a hidden sibling and swapped in whole (`atomic_dir`); output locations checked before any work
(`check_output_dir`, `check_output_file`, `check_result_dir`).

An interrupted run therefore never leaves a file that looks complete, nor a folder that mixes two
results; `os.replace` is atomic on POSIX when source and target are on the same file system, which the
same folder guarantees.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

from iimdepth.errors import InputError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success rename it to `path`, on error delete it.

    The temporary name keeps the target's suffix (so writers that pick the format from the suffix,
    e.g. OpenCV, still work) unless `suffix` is given.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    suffix = target.suffix if suffix is None else suffix
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.stem}.", suffix=f".part{suffix}", dir=target.parent)
    os.close(fd)
    # mkstemp creates 0600 files; give the result the mode an ordinary open() would (0666 & ~umask).
    os.chmod(tmp_name, 0o666 & ~_umask())
    tmp = Path(tmp_name)
    try:
        yield tmp
        # again: a writer that replaces the file instead of writing into it (safetensors' save_file)
        # leaves its own 0600 file
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


#: The list of a result folder's own entries, written into it by `atomic_dir` (``manifest=True``): a
#: later run may replace exactly these, and refuses a folder holding anything else (the user's files).
MANIFEST = ".iimdepth-result.json"

#: Test hook: ``IIMDEPTH_TEST_KILL_AT=POINT`` makes the process SIGKILL itself at `kill_point` POINT
#: (``after-<stage>`` of `iimdepth.pipeline.STAGES`, ``before-swap``, ``after-swap``, ``mid-swap``), so tests
#: can check what a hard kill leaves (tests/test_hostile_inputs.py). Unset, it costs one dict look-up.
KILL_ENV = "IIMDEPTH_TEST_KILL_AT"


def kill_point(name: str) -> None:
    """SIGKILL this process when `KILL_ENV` names `name` (test hook, see `KILL_ENV`)."""
    if os.environ.get(KILL_ENV) == name:
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


def _nearest_existing(p: Path) -> Path:
    while not os.path.lexists(p) and p != p.parent:
        p = p.parent
    return p


def check_output_dir(path: str | os.PathLike, *, what: str = "output folder") -> Path:
    """Refuse, before any work, an output folder that cannot be written: an existing file, a path below
    a file, or a folder (or the nearest existing parent of a new one) that is not writable."""
    target = Path(path)
    if os.path.lexists(target) and not target.is_dir():
        raise InputError(f"{target}: the {what} exists and is not a folder")
    base = _nearest_existing(target.parent)
    if not base.is_dir():
        raise InputError(f"{target}: the {what} lies below {base}, which is not a folder")
    for p in ([target] if target.is_dir() else []) + [base]:  # the folder, and its parent for the swap
        if not os.access(p, os.W_OK | os.X_OK):
            raise InputError(f"{target}: the {what} cannot be written ({p} is read-only)")
    _probe(base, target, what)
    return target


def check_output_spares(path: str | os.PathLike, inputs, *, what: str = "output folder") -> None:
    """Refuse an output folder that is replaced whole (``--overwrite``) when it is one of `inputs` (files or
    folders; None entries are skipped) or holds one: the swap would delete the user's data with the
    result written in its place."""
    target = Path(path).resolve()
    for given in inputs:
        if given is None:
            continue
        p = Path(given).resolve()
        if p == target or target in p.parents:
            raise InputError(f"{path}: the {what} {'is' if p == target else 'holds'} the input {given}; writing "
                             f"the result there would delete it: choose another folder")


def _probe(base: Path, target: Path, what: str) -> None:
    """Create and remove a hidden folder in `base`: permissions do not tell everything (/proc and other
    pseudo file systems refuse new entries to root too), and this must fail before the work, not after."""
    import tempfile

    try:
        os.rmdir(tempfile.mkdtemp(prefix=".iimdepth-probe-", dir=base))
    except OSError as exc:
        raise InputError(f"{target}: the {what} cannot be written ({base}: {exc.strerror or exc})") from None


def check_output_file(path: str | os.PathLike, *, what: str = "output file") -> Path:
    """`check_output_dir` for a file to be written: refuse an existing folder there, a path below a
    file and a read-only folder."""
    target = Path(path)
    if target.is_dir():
        raise InputError(f"{target}: the {what} is an existing folder")
    base = _nearest_existing(target.parent)
    if not base.is_dir():
        raise InputError(f"{target}: the {what} lies below {base}, which is not a folder")
    if not os.access(base, os.W_OK | os.X_OK):
        raise InputError(f"{target}: the {what} cannot be written ({base} is read-only)")
    _probe(base, target, what)
    return target


def own_entries(folder: Path) -> set[str] | None:
    """The entries of an earlier result in `folder` (its `MANIFEST`), or None where there is none."""
    import json

    try:
        entries = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))["entries"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return {str(e) for e in entries} | {MANIFEST}


def check_result_dir(path: str | os.PathLike, *, what: str = "output folder", overwrite: bool = False,
                     legacy=None) -> Path:
    """`check_output_dir`, and refuse a folder that holds anything but an earlier result (the entries its
    `MANIFEST` lists) unless `overwrite`: a rerun replaces its own earlier result whole, never the
    user's files. Interrupted runs' leftovers beside it (`clean_stale_parts`) are cleared first.
    `legacy(folder) -> set of names or None` recognises a result written before the manifest existed."""
    target = _followed(check_output_dir(path, what=what))
    clean_stale_parts(target)
    if overwrite or not target.is_dir():
        return target
    present = sorted(e.name for e in target.iterdir())
    if not present:
        return target
    own = own_entries(target)
    if own is None and legacy is not None:
        own = legacy(target)
    if own is None:
        raise InputError(f"{target}: the {what} is not empty and holds no earlier iimdepth result "
                         f"(e.g. {present[0]}); choose a new or empty folder")
    foreign = [e for e in present if e not in own]
    if foreign:
        raise InputError(f"{target}: the {what} holds {foreign[0]}, which is no part of the earlier result it "
                         f"replaces; move it or choose another folder")
    return target


def _followed(target: Path) -> Path:
    """A symbolic link to a folder stands for that folder: its result is swapped in there, the link stays."""
    return target.resolve() if target.is_symlink() and target.is_dir() else target


def _part_name(target: Path, tag: str = "") -> str:
    return f".{target.name}.{os.getpid()}{tag}-"


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


_PART_RE = r"(?:(\d+)(-old)?-)?[a-z0-9_]{8}\.part"  # mkdtemp names: PREFIX + 8 of [a-z0-9_] + SUFFIX


def other_writers(target: str | os.PathLike) -> list[int]:
    """PIDs of other live processes that hold a temporary sibling of `target` (a `claim` or an
    `atomic_dir` at work): they are making a result for the same place."""
    import re

    target = Path(target)
    if not target.parent.is_dir():
        return []
    pattern = re.compile(re.escape(f".{target.name}.") + _PART_RE)
    pids = set()
    for e in target.parent.iterdir():
        m = pattern.fullmatch(e.name)
        if m and m.group(1) and int(m.group(1)) != os.getpid() and _pid_alive(int(m.group(1))):
            pids.add(int(m.group(1)))
    return sorted(pids)


class Claim:
    """This process's hold on an output `target` for the length of a job that ends by writing it (a run):
    an empty hidden ``.NAME.PID-*.part`` sibling, which `other_writers` finds and `clean_stale_parts`
    removes once the process is gone. A second process that finds a live one is refused, rather than
    both working and the first result silently replaced by the second. `release` (or leaving a ``with``
    block) removes it."""

    def __init__(self, target: str | os.PathLike) -> None:
        self.target = _followed(Path(target))
        self.path: Path | None = None
        made = [d for d in [self.target.parent, *self.target.parent.parents] if not d.exists()]
        self._refuse_if_taken()
        self.target.parent.mkdir(parents=True, exist_ok=True)
        self._made = made  # removed again on release where still empty (nothing was written)
        self.path = Path(tempfile.mkdtemp(prefix=_part_name(self.target), suffix=".part", dir=self.target.parent))
        try:
            self._refuse_if_taken()  # two starting at once: each sees the other and neither goes on
        except InputError:
            self.release()
            raise

    def __enter__(self) -> "Claim":
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def _refuse_if_taken(self) -> None:
        pids = other_writers(self.target)
        if pids:
            raise InputError(f"{self.target}: another process (PID {pids[0]}) is writing a result there; "
                             f"wait for it to finish or choose another output folder")

    def release(self) -> None:
        if self.path is not None:
            with contextlib.suppress(OSError):
                self.path.rmdir()
            self.path = None
        for d in self._made:  # innermost first
            with contextlib.suppress(OSError):
                d.rmdir()  # only if empty
        self._made = []


def clean_stale_parts(target: str | os.PathLike) -> int:
    """Remove the temporary siblings (``.NAME.PID-*.part``) that killed writers of `target` left; return
    how many. A kill in the middle of the fallback swap leaves `target` absent and the earlier result as
    ``.NAME.PID-old-*.part``: that is renamed back. Temporaries of a live process are left alone."""
    import re
    import shutil

    target = Path(target)
    parent = target.parent
    if not parent.is_dir():
        return 0
    n = 0
    pattern = re.compile(re.escape(f".{target.name}.") + _PART_RE)  # (the older form had no PID)
    for e in sorted(parent.iterdir()):
        m = pattern.fullmatch(e.name)
        if not m or (m.group(1) and _pid_alive(int(m.group(1)))):
            continue
        if m.group(2) and not os.path.lexists(target):
            os.replace(e, target)  # the earlier complete result, back in place
        elif e.is_dir() and not e.is_symlink():
            shutil.rmtree(e, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                e.unlink()
        n += 1
    return n


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (22, 38, 95):  # EINVAL, ENOSYS, EOPNOTSUPP: this file system cannot exchange
        return False
    raise OSError(err, os.strerror(err), str(b))


def swap_in(tmp: Path, target: Path) -> None:
    """Put the complete folder `tmp` at `target`, replacing what is there: one atomic exchange where the
    file system has it, else two renames (a kill between them is repaired by `clean_stale_parts`)."""
    import shutil

    if not os.path.lexists(target):
        os.replace(tmp, target)
        return
    kill_point("before-swap")
    if _exchange(tmp, target):
        kill_point("after-swap")
        shutil.rmtree(tmp)  # now the earlier result
        return
    old = Path(tempfile.mkdtemp(prefix=_part_name(target, "-old"), suffix=".part", dir=target.parent))
    os.replace(target, old)
    try:
        kill_point("mid-swap")
        os.replace(tmp, target)
    except BaseException:  # an exception (not a kill) between the renames: the earlier result goes back
        os.replace(old, target)
        raise
    kill_point("after-swap")
    shutil.rmtree(old)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, overwrite: bool = False, manifest: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside `path`; on success it replaces `path`, on error it is removed.

    A folder output (an HCI scene, a capture, a decode or run result) is therefore either the earlier
    one or the new one, whole (`swap_in`); a kill leaves a hidden ``.NAME.PID-*.part`` sibling that the
    next writer of `path` removes (`clean_stale_parts`). With `manifest`, the folder's entries are listed
    in its `MANIFEST`, so that `check_result_dir` can tell the result from files a user put there.
    """
    import shutil

    target = _followed(Path(path))
    if target.exists() and not overwrite:
        raise InputError(f"{target}: already exists (use overwrite to replace it)")
    target.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_parts(target)
    tmp = Path(tempfile.mkdtemp(prefix=_part_name(target), suffix=".part", dir=target.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        yield tmp
        if manifest:
            import json

            entries = sorted(e.name for e in tmp.iterdir())
            write_text_atomic(tmp / MANIFEST, json.dumps({"entries": entries}, indent=1) + "\n")
        swap_in(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def to_jsonable(obj):
    """Plain JSON types for nested metadata: numpy scalars/arrays, paths and tuples converted,
    non-finite floats as None (JSON has no NaN), anything else by its str()."""
    import math

    import numpy as np

    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    return str(obj)


def write_json_atomic(path: str | os.PathLike, obj) -> Path:
    import json

    return write_text_atomic(path, json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n")
