"""Kernels compiled with numba on first use, and run as plain Python when that is cheaper.

Importing numba and loading a kernel from its on-disk cache costs about half a second, and
compiling a kernel the first time several seconds; a short run spends less than that in
its loops. So a kernel here is a plain Python function until it is called: :func:`kernel`
marks it without importing numba, and the first call outside :func:`as_python` imports
numba, wraps the function in ``numba.njit(cache=True)`` and compiles it, or loads it from
numba's cache (``__pycache__`` next to the source file; numba falls back to a user cache
directory when that is not writable, and ``NUMBA_CACHE_DIR`` moves it). Inside
``with as_python():`` every kernel runs its Python function instead.

Both give the same bits: the kernels are compiled without ``fastmath``, so each ``+`` and
``*`` is one IEEE-754 double operation in the order the source writes it, as in Python.

Notes
-----
A kernel that calls other kernels sees them, once compiled, as numba dispatchers: its
function is rebuilt with the module's globals in which each :class:`Kernel` is replaced
by its dispatcher. :func:`compile_notice` lets the command line say once, before numba's
first compilation (a cold cache), that it is compiling, since that pause is otherwise
silent.
"""

from __future__ import annotations

import contextlib
import functools
import sys
import threading
import types
from collections.abc import Callable, Iterator
from typing import Any

_local = threading.local()  # as_python() depth, per thread
_notice: list[Callable[[], None]] = []  # the callback of the enclosing compile_notice()
_listeners: list[Any] = []  # its listener of numba's compile event, once numba is imported


class Kernel:
    """A function compiled by numba at its first call from Python (see the module notes).

    Attributes
    ----------
    py_func : the plain Python function.
    """

    def __init__(self, py_func: Callable[..., Any], *, inline: bool = False) -> None:
        self.py_func = py_func
        self.inline = inline
        self._dispatcher: Any = None
        functools.update_wrapper(self, py_func)

    def __call__(self, *args: Any) -> Any:
        if getattr(_local, "python", 0):
            return self.py_func(*args)
        return self.dispatcher()(*args)

    def __reduce__(self) -> str:
        return self.__qualname__  # pickled by reference, as a function is

    def dispatcher(self) -> Any:
        """The numba dispatcher (imports numba; compiles nothing until it is called)."""
        if self._dispatcher is None:
            import numba

            f = self.py_func
            scope = dict(f.__globals__)
            for name in f.__code__.co_names:
                if isinstance(scope.get(name), Kernel) and scope[name] is not self:
                    scope[name] = scope[name].dispatcher()
            rebound = types.FunctionType(f.__code__, scope, f.__name__, f.__defaults__)
            rebound.__qualname__ = f.__qualname__
            options = {"inline": "always"} if self.inline else {}
            self._dispatcher = numba.njit(cache=True, **options)(rebound)
            if _notice:
                _listen()
        return self._dispatcher

    @property
    def loaded(self) -> bool:
        """True once this process compiled the kernel or loaded it from the cache."""
        return self._dispatcher is not None and bool(self._dispatcher.overloads)


def kernel(
    py_func: Callable[..., Any] | None = None, *, inline: bool = False
) -> Kernel | Callable[[Callable[..., Any]], Kernel]:
    """Decorator: ``py_func`` becomes a :class:`Kernel` (numba ``njit(cache=True)`` on first
    call). ``@kernel(inline=True)``: numba inlines it into the kernels that call it
    (``inline="always"``). A helper called once or twice per sample that takes the grouped
    arguments is worth it: a call passes each NamedTuple of arrays by value (measured in
    ``docs/performance.md``); the first compilation takes longer."""
    if py_func is None:
        return lambda f: Kernel(f, inline=inline)
    return Kernel(py_func, inline=inline)


@contextlib.contextmanager
def as_python(enabled: bool = True) -> Iterator[None]:
    """Within the block every kernel runs as plain Python (``enabled=False``: no change)."""
    depth = getattr(_local, "python", 0)
    _local.python = depth + bool(enabled)
    try:
        yield
    finally:
        _local.python = depth


@contextlib.contextmanager
def compile_notice(notify: Callable[[], None]) -> Iterator[None]:
    """Within the block, call ``notify()`` once, just before the first compilation that
    numba's cache cannot spare (the command line prints a line on stderr).

    It listens to numba's ``numba:compile`` event, which numba raises only when a cache miss
    makes it compile, from the moment numba is imported: now if it already is, else when a
    kernel first imports it (so, without numba's import).
    """
    _notice[:] = [notify]
    if "numba" in sys.modules:
        _listen()
    try:
        yield
    finally:
        _notice.clear()
        while _listeners:
            from numba.core import event

            event.unregister("numba:compile", _listeners.pop())


def numba_imported() -> None:
    """For a module that imports numba for kernels of its own (plain ``numba.njit``), right
    after its imports: a pending :func:`compile_notice` listens to numba from then on."""
    if _notice:
        _listen()


def _listen() -> None:
    """Call the pending notice at the start of numba's next compilation."""
    if _listeners:
        return
    from numba.core import event

    class Notice(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            if _notice:
                _notice.pop()()

        def on_end(self, ev: event.Event) -> None:
            pass

    _listeners.append(Notice())
    event.register("numba:compile", _listeners[-1])
