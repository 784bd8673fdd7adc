"""Input and output paths of the commands: checked before anything runs, written atomically.

Every command that writes a file names it with a flag (``-o``, ``--log``)
and checks it here first with :func:`check_output`: the output must not be
one of the command's inputs (compared by resolved path and by inode, so a
symlink or hard link to the input counts), must not name a directory or any
other non-regular file, and its folder must exist and take a new file (the
check creates and removes a probe file there, which also catches read-only
mounts such as ``/proc`` when running as root). A refusal is a one-line
``ConfigError`` naming the flag (exit code 2).

Output files are then written with :func:`atomic_write`: to a temporary
name in the same folder, flushed and synced, and renamed over the final
name only on success, so a crash or a full disk never leaves a half-written
file (an old file of that name stays until it is replaced).

Input files are checked with :func:`check_input_file`: a FIFO, a device or
a socket is refused instead of blocking the reader forever.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

from crhil.errors import ConfigError

__all__ = ["atomic_write", "atomic_write_text", "check_input_file", "check_output"]


def _flag_text(flag: str, path: Path) -> str:
    return f"{flag} {path}" if flag else str(path)


def _same_file(a: Path, b: Path) -> bool:
    try:
        if a.resolve() == b.resolve():
            return True
    except (OSError, RuntimeError):
        pass
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return False


def check_input_file(path: str | Path, what: str = "file") -> Path:
    """Refuse an input that is missing, a directory or not a regular file.

    Raises
    ------
    ConfigError
        ``PATH: no such file``, ``PATH: is a directory ...`` or
        ``PATH: is not a regular file (a FIFO, device or socket) ...``.
    """
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{p}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"{p}: is a directory, not a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{p}: is not a regular file (a FIFO, device or socket); crhil reads {what}s only "
                          "from regular files")
    return p


def check_output(path: str | Path, flag: str, inputs: Iterable[str | Path | None] = (), *,
                 suffix: str | None = None, make_parents: bool = False) -> Path:
    """Check an output path before anything runs; returns it as a Path.

    Parameters
    ----------
    path
        The output file the user named.
    flag
        The flag that named it (``-o``, ``--log``), for the message.
    inputs
        Every file the command reads (None entries are skipped); the output
        may be none of them.
    suffix
        Required file name suffix (e.g. ``".png"``), case-insensitive.
    make_parents
        The writer creates missing parent folders (the run log does): then
        the nearest existing ancestor must take a new file.

    Raises
    ------
    ConfigError
        One line naming ``flag``: the output is an input, a directory, not a
        regular file, has the wrong suffix, or its folder is missing or does
        not take a new file.
    """
    p = Path(path)
    where = _flag_text(flag, p)
    if not str(path) or p.name in ("", ".", ".."):
        raise ConfigError(f"{where}: names a directory, not an output file")
    for source in inputs:
        if source is not None and _same_file(p, Path(source)):
            raise ConfigError(f"{where}: is also an input ({source}); refusing to overwrite an input file")
    try:
        st = p.stat()
    except FileNotFoundError:
        st = None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{where}: cannot use this path: {getattr(exc, 'strerror', None) or exc}") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"{where}: is a directory; name the output file")
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{where}: exists and is not a regular file (a FIFO, device or socket)")
    if suffix is not None and p.suffix.lower() != suffix.lower():
        raise ConfigError(f"{where}: the output is written as {suffix.lstrip('.').upper()}; name it *{suffix}")
    folder = p.parent if str(p.parent) else Path(".")
    if make_parents:
        while not folder.exists() and folder != folder.parent:
            folder = folder.parent
    if not folder.is_dir():
        if folder.exists():
            raise ConfigError(f"{where}: {folder} is not a directory")
        raise ConfigError(f"{where}: directory {folder} does not exist")
    _probe(folder, where)
    return p


def _probe(folder: Path, where: str) -> None:
    """Create and remove a file in ``folder``: the only test that holds for root and read-only mounts."""
    try:
        fd, name = tempfile.mkstemp(prefix=".crhil-probe-", dir=folder)
    except OSError as exc:
        raise ConfigError(f"{where}: cannot write in {folder}: {exc.strerror or exc}") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(name)


@contextlib.contextmanager
def atomic_write(path: str | Path, flag: str = "", *, text: bool = False) -> Iterator[IO]:  # type: ignore[type-arg]
    """Open a temporary file beside ``path``; rename it to ``path`` if the block succeeds.

    The file gets the permissions an ordinary ``open`` would give (0666
    less the umask). If the block raises, the temporary file is removed and
    ``path`` is untouched. An OSError while creating, writing or renaming
    becomes a one-line ``ConfigError`` naming ``flag`` and the path.

    Parameters
    ----------
    text
        Yield a UTF-8 text handle instead of a binary one.
    """
    p = Path(path)
    where = _flag_text(flag, p)
    folder = p.parent if str(p.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise ConfigError(f"{where}: cannot write: {exc.strerror or exc}") from None
    try:
        handle: IO = os.fdopen(fd, "w", encoding="utf-8") if text else os.fdopen(fd, "wb")  # type: ignore[type-arg]
        with handle as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; an output is an ordinary file
        os.replace(tmp, p)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise ConfigError(f"{where}: cannot write: {exc.strerror or exc}") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, content: str, flag: str = "") -> Path:
    """Write ``content`` (UTF-8) to ``path`` atomically (see :func:`atomic_write`)."""
    with atomic_write(path, flag, text=True) as fh:
        fh.write(content)
    return Path(path)
