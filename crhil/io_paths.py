"""Input and output paths of the commands: checked before anything runs, written atomically.

Every command that writes a file names it with a flag (``-o``, ``--log``)
and checks it here first with :func:`check_output`: the output must not be
one of the command's inputs (compared by resolved path and by inode, so a
symlink or hard link to the input counts), must not name a directory or any
other non-regular file, and its folder must exist and take a new file (the
check creates and removes a probe file there, which also catches read-only
mounts such as ``/proc`` when running as root). A refusal is a one-line
``ConfigError`` naming the flag (exit code 2).

Every output is created exclusively: an existing file, or a symbolic link
(even a dangling one), of the output's name is refused, never replaced or
followed. :func:`check_output` refuses it before anything runs, and the
writers check again when they create the file (another process may plant
one meanwhile). Output files are written with :func:`atomic_write`: to a
temporary name in the same folder, flushed and synced, then hard-linked
to the final name (``link`` fails on any existing name, a symlink
included) and the temporary removed, so a crash or a full disk never
leaves a half-written file. Streams (the run log) are opened with
:func:`create_exclusive` (``O_CREAT | O_EXCL | O_NOFOLLOW``).

Input files are checked with :func:`check_input_file`: a FIFO, a device or
a socket is refused instead of blocking the reader forever.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

from crhil.errors import ConfigError

__all__ = ["atomic_write", "atomic_write_text", "check_cache_dir", "check_input_file", "check_output",
           "create_exclusive"]

EXISTS_TEXT = "exists; crhil never replaces a file (name a new one, or remove it)"
SYMLINK_TEXT = "is a symbolic link; crhil never writes through one (name a new file)"


def create_exclusive(path: str | Path) -> IO[bytes]:
    """A new file at ``path``, opened for binary writing; never an existing one, never through a symlink.

    Raises ``FileExistsError`` if anything (a symlink included) has that name.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(path, flags, 0o666)
    return os.fdopen(fd, "wb")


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
        st = p.lstat()
    except FileNotFoundError:
        st = None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{where}: cannot use this path: {getattr(exc, 'strerror', None) or exc}") from None
    if st is not None:
        if stat.S_ISLNK(st.st_mode):
            raise ConfigError(f"{where}: {SYMLINK_TEXT}")
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"{where}: is a directory; name the output file")
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{where}: exists and is not a regular file (a FIFO, device or socket)")
        raise ConfigError(f"{where}: {EXISTS_TEXT}")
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
    """Open a temporary file beside ``path``; link it to ``path`` if the block succeeds.

    ``path`` must not exist (a symlink of that name counts): the link
    fails then, and nothing is replaced. The file gets the permissions an
    ordinary ``open`` would give (0666 less the umask). If the block
    raises, the temporary file is removed and ``path`` is untouched. An
    OSError while creating, writing or linking becomes a one-line
    ``ConfigError`` naming ``flag`` and the path.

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
        _publish(Path(tmp), p)
    except FileExistsError:
        Path(tmp).unlink(missing_ok=True)
        what = SYMLINK_TEXT if p.is_symlink() else EXISTS_TEXT
        raise ConfigError(f"{where}: {what}") from None
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise ConfigError(f"{where}: cannot write: {exc.strerror or exc}") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _publish(tmp: Path, path: Path) -> None:
    """Give the finished ``tmp`` the name ``path``, which must not exist; ``tmp`` is gone after."""
    try:
        os.link(tmp, path)  # fails on any existing name, and never follows a symlink
    except FileExistsError:
        raise
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
            raise
        # No hard links here (FAT, some FUSE mounts): copy into an exclusively created file.
        with create_exclusive(path) as out, open(tmp, "rb") as src:
            shutil.copyfileobj(src, out)
            out.flush()
            os.fsync(out.fileno())
    tmp.unlink()


def check_cache_dir(path: Path) -> None:
    """Refuse a compiled-model cache that another user could write (they could plant a library crhil loads).

    A missing cache is created, readable and writable by its owner only.

    Raises
    ------
    ConfigError
        One line: the folder is writable by its group or by anyone, or
        belongs to another user, or is not a folder.
    """
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = path.stat()
    except OSError as exc:
        raise ConfigError(f"cache {path}: cannot use it: {exc.strerror or exc} (CRHIL_CACHE_DIR overrides)") from None
    if not stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"cache {path}: is not a directory; CRHIL_CACHE_DIR names another")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) or st.st_uid != os.getuid():
        who = "another user's" if st.st_uid != os.getuid() else f"writable by others (mode {st.st_mode & 0o777:o})"
        raise ConfigError(f"cache {path}: is {who}, and crhil loads the compiled libraries it holds: refusing it "
                          f"(chmod go-w {path}, or set CRHIL_CACHE_DIR to a private folder)")


def atomic_write_text(path: str | Path, content: str, flag: str = "") -> Path:
    """Write ``content`` (UTF-8) to ``path`` atomically (see :func:`atomic_write`)."""
    with atomic_write(path, flag, text=True) as fh:
        fh.write(content)
    return Path(path)
