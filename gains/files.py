"""Safe file output for every command: what may be written, and writing it atomically.

One rule for every output path (gain tables, calibrations, JSON, plots, reports,
telemetry): it is either a new name in an existing, writable directory or an existing
*regular* file (never a directory, a device such as /dev/full, a FIFO, a socket or a
symbolic link - an atomic rename would replace any of those with a plain file), and it
is never also one of the command's inputs (`check_distinct`, resolved paths and
`os.path.samefile`, so `./t.bfg`, `t.bfg` and a hard link are one file).

`atomic_write(path, data)` writes a temporary file in the same directory, fsyncs it and
renames it over `path`; on any failure (ENOSPC, EIO, an interrupt) the temporary file is
removed and `path` is left as it was. Errors are `OutputPathError` (a `ConfigError`: the
CLI prints one line naming the path and exits 2). Standard library only.
"""
from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

from gains.config_validation import ConfigError


class OutputPathError(ConfigError):
    """An output path that must not be written, or a write that failed; names the path."""


def _label(option: str | None, path) -> str:
    return f"{option} {path}" if option else f"{path}"


def _nearest_existing(p: Path) -> Path:
    q = p.absolute().parent
    while not q.exists() and q != q.parent:
        q = q.parent
    return q


def _check_parent(p: Path, where: str, parents: bool) -> None:
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.exists():
        if not parents:
            raise OutputPathError(f"{where}: directory {parent} does not exist")
        parent = _nearest_existing(p)
    if not parent.is_dir():
        raise OutputPathError(f"{where}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputPathError(f"{where}: directory {parent} is not writable")


def check_output_path(path, option: str | None = None, parents: bool = False) -> Path:
    """Refuse an output path that is not a regular file or a new name; returns it.

    parents: missing parent directories are allowed (the caller creates them: only for a
    command's own default destination, e.g. out/run/); otherwise the parent must exist.
    Creates nothing.
    """
    p = Path(path)
    where = _label(option, p)
    if str(p) in ("", "-"):
        raise OutputPathError(f"{where}: not a file name")
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise OutputPathError(f"{where}: {exc.strerror}") from None
    if st is not None:
        if stat.S_ISLNK(st.st_mode):
            raise OutputPathError(f"{where}: is a symbolic link; give the file it points to")
        if stat.S_ISDIR(st.st_mode):
            raise OutputPathError(f"{where}: is a directory, expected a file")
        if not stat.S_ISREG(st.st_mode):
            raise OutputPathError(f"{where}: is not a regular file (a device, FIFO or socket); "
                                  f"refusing to replace it")
        if not os.access(p, os.W_OK):
            raise OutputPathError(f"{where}: is not writable")
    _check_parent(p, where, parents)
    return p


def check_output_dir(path, option: str | None = None, parents: bool = False) -> Path:
    """An output directory: an existing writable directory, or a new name that can be
    created (in an existing parent unless `parents`). Creates nothing."""
    p = Path(path)
    where = _label(option, p)
    if p.is_symlink() and not p.is_dir():
        raise OutputPathError(f"{where}: is a dangling symbolic link")
    if p.exists():
        if not p.is_dir():
            raise OutputPathError(f"{where}: exists and is not a directory")
        if not os.access(p, os.W_OK | os.X_OK):
            raise OutputPathError(f"{where}: directory is not writable")
        return p
    _check_parent(p, where, parents)
    return p


def _same(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_distinct(inputs: dict, outputs: dict) -> None:
    """Refuse when an output names the same file as an input or as another output.

    inputs / outputs: {option name: path or None}; None and '-' (stdout) are skipped.
    """
    ins = [(o, Path(p)) for o, p in inputs.items() if p not in (None, "", "-")]
    outs = [(o, Path(p)) for o, p in outputs.items() if p not in (None, "", "-")]
    for i, (oo, po) in enumerate(outs):
        for oi, pi in ins:
            if _same(po, pi):
                raise OutputPathError(f"{oo} {po} is the input {oi}: refusing to overwrite "
                                      f"an input; give another output path")
        for oo2, po2 in outs[i + 1:]:
            if _same(po, po2):
                raise OutputPathError(f"{oo} and {oo2} name the same file {po}")


def atomic_write(path, data: bytes | str, option: str | None = None) -> Path:
    """Write `data` to `path` atomically (temp file in the same directory, fsync, rename).

    Checks the path first (`check_output_path`); on failure nothing is left behind and an
    existing file at `path` is unchanged. Returns the path.
    """
    p = check_output_path(path, option)
    raw = data.encode() if isinstance(data, str) else bytes(data)
    fd, tmp = tempfile.mkstemp(dir=p.parent if str(p.parent) else ".", prefix=f".{p.name}.",
                               suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(raw)
            fh.flush()
            os.fsync(fh.fileno())
        if p.exists():
            os.chmod(tmp, stat.S_IMODE(os.stat(p).st_mode))
        else:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, p)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise OutputPathError(f"cannot write {_label(option, p)}: "
                                  f"{exc.strerror or exc}") from None
        raise
    return p
