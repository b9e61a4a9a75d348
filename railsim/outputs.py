"""The output policy of every command that writes a file or a folder.

- An output is never one of the command's inputs, nor another of its outputs: the same device
  and inode count as the same file, so hard and symbolic links are caught too.
- An output path is a new name, a regular file (a folder for the folder outputs) or a
  symbolic link to one; a device node, a FIFO or a socket is refused. A symbolic link is
  followed: the file it points to is replaced and the link stays.
- An existing output is replaced only with ``--force`` (as ``railsim recover``, like
  ``ros2 bag record``, which refuses an existing output).
- The output is written to ``NAME.tmp`` beside it, created with ``O_EXCL`` and locked
  (``flock``) for as long as it is written, and renamed to ``NAME`` only when complete; a
  second writer to the same name finds the lock and is refused, so two writers never
  interleave. A failure or an interrupt removes the ``.tmp`` and leaves what was at ``NAME``
  as it was. A recording (``simulate``) is written to ``NAME.partial`` instead, and keeps it
  when interrupted or killed: it is a log ``railsim recover NAME.partial -o NAME`` completes.
- SIGINT and SIGTERM unwind the command as Ctrl-C does (:class:`Interrupted`), so every
  temporary is removed; the exit status is 128 + the signal number (130, 143).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import signal
import stat
import sys
import threading
from collections.abc import Iterator, Mapping, Sequence
from types import TracebackType
from typing import Any

#: Suffix of the file (or folder) an output is written to before it is renamed into place.
TEMPORARY_SUFFIX = ".tmp"
#: Suffix of a recording's file while it is written: kept when the recording is interrupted.
PARTIAL_SUFFIX = ".partial"


class OutputError(ValueError):
    """An output the policy refuses (a usage error: the command has not started)."""


class OutputBusyError(RuntimeError):
    """Another process is writing the same output now."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM received; raised in the main thread, it unwinds as Ctrl-C does.

    Attributes
    ----------
    signum : int
        The signal's number; the command's exit status is ``128 + signum``.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


def interruption(exc: BaseException | None) -> KeyboardInterrupt | None:
    """The interrupt ``exc`` is or comes from, if any.

    A signal that arrives while compiled code runs raises in the handler as that code returns,
    and Python reports it as a SystemError ("returned a result with an exception set") caused
    by the interrupt: it is the interrupt all the same.
    """
    seen = 0
    while exc is not None and seen < 16:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return None


#: The signals received inside :func:`signals_as_interrupts`, in order.
_received: list[int] = []


def exit_status(exc: KeyboardInterrupt) -> int:
    """130 for Ctrl-C, 143 for SIGTERM: the signal ``exc`` carries, else the first received
    (a library that catches the signal raises its own KeyboardInterrupt), else SIGINT."""
    return 128 + getattr(exc, "signum", _received[0] if _received else signal.SIGINT)


@contextlib.contextmanager
def signals_as_interrupts() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` in the main thread inside the block
    (elsewhere, where handlers cannot be set, the block runs as it is)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        # the first signal unwinds the command; one that comes while it unwinds (a second
        # Ctrl-C, or a library that passes the signal on) must not cut the clean-up short
        # (polars, for one, turns SIGINT into its own KeyboardInterrupt and passes the signal
        # on: it reaches this handler while that interrupt unwinds)
        _received.append(signum)
        if len(_received) == 1 and interruption(sys.exception()) is None:
            raise Interrupted(signum)

    _received.clear()
    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM held back (blocked) inside the block, delivered when it ends."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = {signal.SIGINT, signal.SIGTERM}
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def write_parquet(
    frame: Any, path: str | os.PathLike, metadata: Mapping[str, str] | None = None
) -> None:
    """``frame`` (a polars DataFrame) to a parquet file at ``path`` (zstd), with ``metadata``
    in its schema's key-value metadata.

    Written by pyarrow, not polars: polars' parquet sink turns a SIGINT that lands while it
    writes into a panic of its worker threads, whose Rust backtrace reaches the standard
    error after the command's one-line message; pyarrow finishes the file, and the interrupt
    is raised when it returns (the :class:`AtomicOutput` around it then removes the file).
    """
    import pyarrow.parquet as pq

    arrow = frame.to_arrow()
    if metadata:
        arrow = arrow.replace_schema_metadata({**(arrow.schema.metadata or {}), **metadata})
    pq.write_table(arrow, path, compression="zstd")


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def _same(a: os.stat_result, b: os.stat_result) -> bool:
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _stat(path: str) -> os.stat_result | None:
    try:
        return os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return None


def check_outputs(
    outputs: Mapping[str, str | os.PathLike | None],
    inputs: Sequence[str | os.PathLike] = (),
    *,
    force: bool = False,
    folder: bool = False,
) -> None:
    """Refuse, before any work, the outputs the policy does not allow.

    Parameters
    ----------
    outputs : mapping of str to path or None
        ``option -> path`` (``{"--out": "est.parquet", "--rrd": None}``); None is no output.
    inputs : sequence of paths
        The files the command reads.
    force : bool
        An existing output may be replaced.
    folder : bool
        The outputs are folders (``report``, ``sweep``, ``demo``): an existing one must be a
        folder, and an empty one is replaced without ``force``; no input may be inside one.

    Raises
    ------
    OutputError
        An output is an input or another output, is not a regular file (a folder), its folder
        does not exist or is not writable, or it exists and ``force`` is False. One line,
        naming the option and the path.
    """
    given = {flag: os.fspath(p) for flag, p in outputs.items() if p is not None}
    ins = [(os.fspath(p), _stat(os.fspath(p))) for p in inputs]
    seen: list[tuple[str, str, str, os.stat_result | None]] = []
    for flag, path in given.items():
        target = os.path.realpath(path)
        parent = os.path.dirname(target)
        if not os.path.isdir(parent):
            raise OutputError(f"cannot write {flag} {path}: folder {parent} does not exist")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise OutputError(f"cannot write {flag} {path}: folder {parent} is not writable")
        st = _stat(target)
        for inp, ist in ins:
            same = (st is not None and ist is not None and _same(st, ist)) or (
                target == os.path.realpath(inp)
            )
            if same:
                how = "" if os.path.abspath(path) == os.path.abspath(inp) else " through a link"
                raise OutputError(f"{flag} {path} is the input {inp}{how}; write to another file")
            if folder and os.path.realpath(inp).startswith(target + os.sep):
                raise OutputError(f"{flag} {path} holds the input {inp}; write to another folder")
        for other_flag, other_path, other_target, other_st in seen:
            if target == other_target or (st is not None and other_st and _same(st, other_st)):
                raise OutputError(
                    f"{flag} {path} and {other_flag} {other_path} are the same file; give two names"
                )
        seen.append((flag, path, target, st))
        if st is None:
            continue
        if folder:
            if not stat.S_ISDIR(st.st_mode):
                raise OutputError(f"cannot write {flag} {path}: it is {_kind(st.st_mode)}")
            if not force and os.listdir(target):
                raise OutputError(
                    f"{flag} {path} exists and is not empty; pass --force to replace the folder"
                )
            continue
        if not stat.S_ISREG(st.st_mode):
            raise OutputError(
                f"cannot write {flag} {path}: it is {_kind(st.st_mode)}, not a regular file"
            )
        if not force:
            raise OutputError(f"{flag} {path} exists; pass --force to replace it")


def _lock(fd: int, shown: str, final: str) -> None:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise OutputBusyError(
            f"{final}: another process is writing it now ({shown} is locked); "
            "wait for it or write to another name"
        ) from None


def _claim(partial: str, shown: str, final: str, *, directory: bool) -> int:
    """Create ``partial`` exclusively and lock it; the open descriptor holds the lock."""
    for _ in range(3):
        try:
            if directory:
                os.mkdir(partial)
                fd = os.open(partial, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
            else:
                fd = os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
        except FileExistsError:
            try:
                held = os.open(partial, os.O_RDONLY | os.O_CLOEXEC)
            except FileNotFoundError:
                continue  # the other writer has just renamed it: try again
            _lock(held, shown, final)
            os.close(held)
            if partial.endswith(PARTIAL_SUFFIX):
                what = f"a recording a killed run left (railsim recover {shown} -o FILE)"
            else:
                what = "left by a killed write"
            raise OutputBusyError(f"{shown} exists, {what}; remove it to write {final}") from None
        except OSError as exc:
            raise type(exc)(exc.errno, f"cannot write: {exc.strerror}", final) from None
        _lock(fd, shown, final)
        return fd
    raise OutputBusyError(f"{final}: other processes keep writing it; write to another name")


class AtomicOutput:
    """One output written to ``NAME.tmp`` (``NAME.partial``) and renamed to ``NAME`` when complete.

    Parameters
    ----------
    path : str or os.PathLike
        The output. A symbolic link is followed (the file it points to is replaced).
    keep_interrupted : bool
        A recording: write to ``NAME.partial`` and, on an interrupt (KeyboardInterrupt,
        :class:`Interrupted`), keep it instead of removing it; a note on the exception says
        so. Otherwise the temporary is ``NAME.tmp``, removed on any failure.
    directory : bool
        The output is a folder: ``NAME.tmp/`` is created, filled and renamed; an existing
        ``NAME`` is removed only once the new one is complete.

    Attributes
    ----------
    path : str
        The final name (symbolic links resolved).
    partial : str
        Where to write: ``path + ".tmp"`` (``".partial"`` for a recording).

    Raises
    ------
    OSError
        ``path`` is a folder (for a file output) or its folder cannot be written.
    OutputError
        ``path`` exists and is not a regular file (a folder, for a folder output).
    OutputBusyError
        The temporary exists: another process is writing it now, or one was killed.

    Notes
    -----
    Use as a context manager: leaving the block normally renames the temporary into place
    (after ``fsync``), leaving it with an exception removes it (or keeps it, see
    ``keep_interrupted``). The temporary stays locked while it is written, so a second writer
    can tell a live write from one left by a killed process.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        keep_interrupted: bool = False,
        directory: bool = False,
    ) -> None:
        self.given = os.fspath(path)
        self.path = os.path.realpath(self.given)
        suffix = PARTIAL_SUFFIX if keep_interrupted else TEMPORARY_SUFFIX
        self.partial = self.path + suffix
        self.shown = self.given + suffix
        self._directory = directory
        self._keep = keep_interrupted
        st = _stat(self.path)
        if st is not None:
            if directory and not stat.S_ISDIR(st.st_mode):
                raise OutputError(f"cannot write {self.given}: it is {_kind(st.st_mode)}")
            if not directory and stat.S_ISDIR(st.st_mode):
                raise IsADirectoryError(errno.EISDIR, "cannot write: it is a folder", self.given)
            if not directory and not stat.S_ISREG(st.st_mode):
                raise OutputError(
                    f"cannot write {self.given}: it is {_kind(st.st_mode)}, not a regular file"
                )
        # a new name is committed without replacing: a file another process created there
        # meanwhile is not overwritten (the new output is then kept as the temporary)
        self._new = st is None
        self._fd: int | None = None
        try:
            with _signals_held():  # no interrupt between creating the temporary and owning it
                self._fd = _claim(self.partial, self.shown, self.given, directory=directory)
                if st is not None and not directory:
                    with contextlib.suppress(OSError):
                        os.fchmod(self._fd, stat.S_IMODE(st.st_mode))
        except BaseException:
            # an interrupt held back above lands here, before the caller's ``with``
            if self._fd is not None:
                self.discard()
            raise

    @property
    def fd(self) -> int:
        """The descriptor of the temporary (it holds the lock)."""
        if self._fd is None:
            raise ValueError(f"{self.partial} is closed")
        return self._fd

    def commit(self) -> None:
        """Rename the complete temporary to the final name (idempotent once done)."""
        if self._fd is None:
            return
        try:
            if self._directory:
                self._commit_folder()
            else:
                os.fsync(self._fd)
                self._commit_file()
        finally:
            self._release()

    def _commit_file(self) -> None:
        if not self._new:
            os.replace(self.partial, self.path)
            return
        try:
            os.link(self.partial, self.path)  # fails if the name has been taken meanwhile
        except FileExistsError:
            self._fd, fd = None, self._fd  # keep the temporary: it is the only copy
            if fd is not None:
                os.close(fd)
            raise OutputBusyError(
                f"{self.given} was created by another process while this one wrote it; "
                f"the new output is kept as {self.shown}"
            ) from None
        except OSError:  # a file system without hard links
            os.replace(self.partial, self.path)
            return
        os.unlink(self.partial)

    def _commit_folder(self) -> None:
        if not os.path.lexists(self.path):
            os.rename(self.partial, self.path)
            return
        old = f"{self.path}.old-{os.getpid()}"
        os.rename(self.path, old)
        try:
            os.rename(self.partial, self.path)
        except BaseException:
            os.rename(old, self.path)
            raise
        shutil.rmtree(old, ignore_errors=True)

    def discard(self) -> None:
        """Remove the temporary (idempotent)."""
        if self._fd is None:
            return
        try:
            if self._directory:
                shutil.rmtree(self.partial, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.partial)
        finally:
            self._release()

    def keep(self) -> None:
        """Leave the temporary where it is and release it."""
        self._release()

    def _release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> AtomicOutput:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None:
            self.commit()
            return
        interrupted = interruption(exc) is not None
        if interrupted and self._keep:
            self.keep()
            size = _stat(self.partial)
            held = f"{size.st_size} bytes" if size else "what was written"
            exc.add_note(
                f"kept {held} recorded in {self.shown}: "
                f"railsim recover {self.shown} -o {self.given}"
            )
            return
        self.discard()
        if interrupted:
            exc.add_note(
                f"{self.given} not written"
                if self._new
                else f"nothing written, {self.given} as it was"
            )
        elif isinstance(exc, OSError) and not exc.filename:
            # a library's write error (disk full, file too large) names no file: name ours
            reason = exc.strerror or str(exc) or type(exc).__name__
            raise OSError(exc.errno, f"cannot write: {reason}", self.given) from exc
