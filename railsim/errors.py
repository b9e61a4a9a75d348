"""One-line descriptions of the failures the command line reports."""

from __future__ import annotations


def describe(exc: BaseException) -> str:
    """A one-line message naming the problem, without a traceback."""
    if isinstance(exc, FileNotFoundError):
        return f"no such file: {exc.filename or exc}"
    if isinstance(exc, PermissionError):
        return f"permission denied: {exc.filename or exc}"
    if isinstance(exc, IsADirectoryError):
        return f"is a directory: {exc.filename or exc}"
    if isinstance(exc, OSError) and exc.filename:
        return f"{exc.strerror or exc}: {exc.filename}"
    text = str(exc).strip().splitlines()
    first = text[0] if text else ""
    return first or type(exc).__name__
