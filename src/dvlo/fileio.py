"""Atomic writes: every output file appears whole or not at all. And reading inputs so that a bad file becomes a
`DvloInputError` naming it."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any


def _read_umask() -> int:
    mask = os.umask(0)  # the only way to read it is to set it; done once, at import, before any threads
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def read_lines(path: Path, what: str) -> list[str]:
    """The lines of a text file; a missing or undecodable file becomes a DvloInputError naming it."""
    from dvlo.errors import DvloInputError

    try:
        return path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise DvloInputError(path, f"cannot read {what} ({e.__class__.__name__})") from None


def read_config_file(path: Path, from_json: Callable[[str], Any], what: str) -> Any:
    """`from_json` of a JSON file of config fields; a missing or invalid file becomes a DvloInputError naming it
    and, for a pydantic validation error, its first wrong field."""
    from dvlo.errors import DvloInputError

    if not path.is_file():
        raise DvloInputError(path, f"no such {what} config file")
    try:
        return from_json(path.read_text())
    except UnicodeDecodeError:
        raise DvloInputError(path, f"cannot read {what} config (UnicodeDecodeError)") from None
    except ValueError as e:
        raise DvloInputError(path, f"invalid {what} config: {_first_error(e)}") from None


def _first_error(e: ValueError) -> str:
    errors = getattr(e, "errors", None)  # pydantic.ValidationError, whose own first line only counts the errors
    if callable(errors) and errors():
        err = errors()[0]
        msg = err["msg"].removeprefix("Value error, ")  # a validator's message names its field already
        return f"field {'.'.join(map(str, err['loc']))}: {msg}" if err["loc"] else msg
    return str(e).splitlines()[0]


# A temporary is named after its file, the writing process and 8 random characters: .NAME.PID.RANDOM.tmp[.suffix].
# The PID lets a later run tell a temporary of a killed process (SIGKILL runs no cleanup) from one being written.
_TEMPORARY = re.compile(r"^\..+\.(?P<pid>\d+)\.[A-Za-z0-9_]{8}\.tmp(\.[A-Za-z0-9]+)?$")


def _temporary_prefix(name: str) -> str:
    return f".{name}.{os.getpid()}."


def remove_stale_temporaries(folder: str | Path) -> list[Path]:
    """Remove the temporaries in `folder` (files or trees) whose writing process no longer runs; return them."""
    removed = []
    for entry in Path(folder).iterdir() if Path(folder).is_dir() else ():
        m = _TEMPORARY.match(entry.name)
        if m is None or _running(int(m["pid"])):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Keep the suffix so writers that infer a format from it (PIL, matplotlib) still work.
    fd, tmp = tempfile.mkstemp(prefix=_temporary_prefix(path.stem), suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes files 0600; give the result the mode a plain open() would have.
        os.chmod(tmp_path, 0o666 & ~_UMASK)
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Build a folder under a temporary name beside `path` and move it into place when the block succeeds.

    Used where a command writes a whole tree (convert-raw, simulate): a failure leaves no half-written tree.
    An existing `path` is merged into: its files of the same names are replaced.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=_temporary_prefix(path.name), suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_UMASK)  # mkdtemp makes 0700
        if not path.exists():
            os.replace(tmp, path)
        else:
            for src in sorted(tmp.rglob("*")):
                if src.is_file():
                    dst = path / src.relative_to(tmp)
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(src, dst)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
