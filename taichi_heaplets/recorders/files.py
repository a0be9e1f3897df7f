"""Atomic file writes: every output goes to a temporary file in the same folder and is
renamed into place once complete, so an interrupted or killed run never leaves a
half-written file behind (at worst a stray ``.*.tmp*`` file: ``remove_stray_temporaries``
deletes those of a run folder when the run is resumed, and of a sweep folder when its
sweep starts again). An OSError raised while writing
names the file it was writing (``OSError.filename``), so that "[Errno 28] No space
left on device" says where."""
from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path
from typing import Iterator


def file_in_the_way(folder: str | os.PathLike) -> Path | None:
    """The file that keeps ``folder`` from being a folder (it, or one above it, is a
    file), or None."""
    folder = Path(folder)
    for p in (folder, *folder.parents):
        if p.exists():
            return None if p.is_dir() else p
    return None


def not_a_folder(path: str | os.PathLike, give: str) -> str | None:
    """What is wrong with ``path`` as a folder to read, or None where it is one: no such
    folder, or a file (then the folder it is in); ``give`` says what to give instead
    ("a run folder (heaplets run)"). One wording for every command that reads a folder."""
    path = Path(path)
    if path.is_dir():
        return None
    if path.exists():
        there = "the current folder" if path.parent == Path(".") else path.parent
        return f"{path}: a file, not a folder; give {give} (the file is in {there})"
    return f"{path}: no such folder; give {give}"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` (same suffix, so writers that infer the
    format from it still work); on success it is renamed onto ``path``, on error removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        if isinstance(e, OSError) and e.filename is None:
            e.filename = str(path)
        raise


TEMPORARY = re.compile(r"^\..+\.tmp(\d*)(\.[^.]+)?$")     # what atomic_path writes first (the writer's pid)


def _writer_gone(match: re.Match) -> bool | None:
    """Whether the process that wrote a temporary file (its pid in the name) has ended: None
    where the name holds no pid (no file of ``atomic_path``'s), True for this process (which
    has written nothing yet where it looks)."""
    if not match.group(1):
        return None
    if int(match.group(1)) == os.getpid():
        return True
    try:
        os.kill(int(match.group(1)), 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError, ValueError):
        return False
    return False


def remove_stray_temporaries(directory: str | os.PathLike, *, writers_gone: bool = False,
                             names: re.Pattern | None = None) -> list[Path]:
    """Delete the temporary files that atomic writes killed part-way left in ``directory``
    and below. Call it only while no process writes there, or with ``writers_gone``: then
    only those whose name holds the pid of a process that has ended (a sweep folder, which
    holds no lock, may have another sweep of this machine writing into it). ``names``: only
    the files at the top of ``directory`` whose name it matches (a folder not the package's
    own, such as accuracy's -o). Returns those removed."""
    removed = []
    found = Path(directory).glob(".*") if names is not None else Path(directory).rglob(".*")
    for p in sorted(found):
        match = TEMPORARY.match(p.name)
        if not (p.is_file() and match) or (names is not None and not names.match(p.name)):
            continue
        if not writers_gone or _writer_gone(match):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                removed.append(p)
    return removed


def timestamp() -> str:
    """The local date and time with its offset from UTC, as the files written record it
    (2026-12-25T10:04:00+0000)."""
    import time
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_npy(path: str | os.PathLike, array) -> None:
    """Save one array as ``.npy`` atomically."""
    import numpy as np
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, array)


def write_npz(path: str | os.PathLike, compress: bool = True, **arrays) -> None:
    """Save arrays as ``.npz`` atomically."""
    import numpy as np
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            (np.savez_compressed if compress else np.savez)(f, **arrays)
