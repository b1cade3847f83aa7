"""Compiled flight kernels: one function, run compiled by numba or as plain Python.

Consumes: functions marked :func:`kernel` (the vehicle's math: physics, sensor model, SMC,
allocation), written for numba's nopython mode: scalars, float64 arrays (or lists in the
plain run), tuples; no objects.
Publishes: :func:`pick` - the compiled form of an entry kernel (``numba.njit(cache=True)``, no
fastmath, so a compiled run rounds as the plain one does) or the plain function itself;
:func:`warm` - compile or load every entry kernel once, before a launcher starts processes.

A kernel stays an ordinary Python function (its callers pay nothing); :func:`kernel` also
registers it with numba (``register_jitable``) when numba is first needed, so compiled kernels
call compiled kernels. Whether a caller runs compiled is its own argument (``jit=True`` on
:class:`sitl.vehicle.VehicleSim`, :class:`sitl.physics.TricopterPhysics`, ...); without numba
every kernel runs as Python, with one warning.

The on-disk cache is numba's own, in the ``__pycache__`` beside each source (``NUMBA_CACHE_DIR``
may move it). Numba checks an entry against its own source file only; an entry kernel that
calls kernels of other files carries a digest of their source in its cache name, so an edit
anywhere in the chain recompiles it instead of loading stale code.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import inspect
import sys
import tempfile
import time
import types
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["available", "direct", "entry", "kernel", "pick", "warm"]

_KERNELS: dict[Callable, Callable | None] = {}  # kernel -> its compiled implementation or None
_ENTRIES: dict[Callable, Callable[[], tuple] | None] = {}  # entry -> its example arguments
_COMPILED: dict[Callable, Any] = {}
_REGISTERED: set[Callable] = set()
_numba: Any = None
_state = {"tried": False, "warned": False}


def kernel(fn: Callable | None = None, *, compiled: Callable | None = None):
    """Mark ``fn`` as a flight kernel and return it unchanged.

    ``compiled``: a different body for the compiled form (for a builtin whose compiled
    rounding differs from CPython's, e.g. ``math.hypot``); it must give the same bits.
    """

    def mark(f: Callable) -> Callable:
        _KERNELS[f] = compiled
        return f

    return mark(fn) if fn is not None else mark


def entry(fn: Callable | None = None, *, example: Callable[[], tuple] | None = None):
    """:func:`kernel`, and called from Python. ``example()``: arguments of the types a flight
    passes, for :func:`warm` (evaluated when it runs)."""

    def mark(f: Callable) -> Callable:
        kernel(f)
        _ENTRIES[f] = example
        return f

    return mark(fn) if fn is not None else mark


def available() -> bool:
    """numba can be imported (warns once when it cannot)."""
    if not _state["tried"]:
        _state["tried"] = True
        try:
            import numba
            from numba.extending import overload  # noqa: F401
        except ImportError as exc:  # pragma: no cover - numba is a dependency
            global _numba
            _numba = None
            if not _state["warned"]:
                _state["warned"] = True
                warnings.warn(
                    f"numba is not importable ({exc}): the flight kernels run as plain Python",
                    RuntimeWarning,
                    stacklevel=3,
                )
            return False
        globals()["_numba"] = numba
    return _numba is not None


def _register_all() -> None:
    """Let compiled code call every kernel known so far (its compiled form)."""
    from numba.extending import overload

    for fn, impl in list(_KERNELS.items()):
        if fn in _REGISTERED:
            continue
        _REGISTERED.add(fn)
        body = impl if impl is not None else fn

        def ol(*args, _body=body, **kwargs):
            return _body

        overload(fn, strict=False)(ol)


def _digest(fn: Callable, seen: set | None = None) -> str:
    """Hash of the source of ``fn`` and of every kernel it calls, and of the constants it
    reads from its module (numba freezes them into the compiled code)."""
    seen = set() if seen is None else seen
    seen.add(fn)
    h = hashlib.sha256()
    for f in (fn, _KERNELS.get(fn)):
        if f is None:
            continue
        try:
            h.update(inspect.getsource(f).encode())
        except (OSError, TypeError):
            h.update(f.__qualname__.encode())
        for name in sorted(_names(f.__code__)):
            v = f.__globals__.get(name)
            if v in seen:
                continue
            if callable(v) and v in _KERNELS:
                h.update(_digest(v, seen).encode())
            elif isinstance(v, int | float | tuple | str):
                h.update(f"{name}={v!r}".encode())
    return h.hexdigest()[:12]


def _names(code: types.CodeType) -> set[str]:
    out = set(code.co_names)
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            out |= _names(c)
    return out


def _compile(fn: Callable) -> Any:
    """The numba dispatcher of an entry kernel (compiled lazily, cached on disk)."""
    d = _COMPILED.get(fn)
    if d is None:
        _register_all()
        copy = types.FunctionType(
            fn.__code__, fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__
        )
        copy.__qualname__ = f"{fn.__qualname__}_{_digest(fn)}"
        copy.__module__ = fn.__module__
        copy.__doc__ = fn.__doc__
        d = _numba.njit(cache=True)(copy)
        _COMPILED[fn] = d
    return d


def pick(fn: Callable, jit: bool = True) -> Callable:
    """The compiled form of the entry kernel ``fn`` when ``jit`` and numba is there, else
    ``fn`` itself."""
    if fn not in _KERNELS:
        raise ValueError(f"{fn.__qualname__} is not a kernel")
    if jit and available():
        return _compile(fn)
    return fn


def direct(fn: Callable, *example) -> Callable:
    """The compiled entry ``fn`` for exactly the argument types of ``example``, called without
    numba's dispatch (which types every argument on every call: about 0.25 us of a vehicle
    step). Only for a caller that passes those types every time (arrays of the same dtype,
    dimensions and layout, ints, floats); ``fn`` itself without numba."""
    d = pick(fn, True)
    if d is fn:
        return fn
    sig = tuple(_numba.typeof(a) for a in example)
    d.compile(sig)
    cres = d.overloads.get(sig)
    return getattr(cres, "entry_point", None) or d


@contextlib.contextmanager
def _compile_lock():
    """An exclusive lock (``flock``) per source tree, in the temporary directory; none where
    it cannot be had."""
    root = str(Path(__file__).resolve().parents[1])
    name = f"tiltswarm-flight-kernels-{hashlib.sha256(root.encode()).hexdigest()[:12]}.lock"
    try:
        f = open(Path(tempfile.gettempdir()) / name, "a")  # noqa: SIM115 - held over the block
    except OSError:
        yield
        return
    with f:
        with contextlib.suppress(OSError):
            fcntl.flock(f, fcntl.LOCK_EX)
        yield


def warm(out=None, names: tuple[str, ...] | None = None) -> float:
    """Compile (or load from the on-disk cache) every entry kernel imported so far for the
    argument types of its example (``names``: only the entries of these names). Says
    "compiling the flight kernels (first run) ..." on ``out`` (stderr) and the time taken
    when the cache was cold, nothing otherwise. Returns the seconds taken (0 without numba).

    The kernels register when their modules are imported (this base package imports none):
    ``python -m sitl.warm`` imports every one and warms them, which a launcher runs once
    before it starts its vehicle processes, so that they load the compiled code instead of
    racing to compile it."""
    if not available():
        return 0.0
    out = sys.stderr if out is None else out
    t0 = time.perf_counter()
    cold = False
    with _compile_lock():  # processes started together compile once, the others load
        for fn, example in list(_ENTRIES.items()):
            if example is None or (names is not None and fn.__name__ not in names):
                continue
            args = example()
            d = _compile(fn)
            sig = tuple(_numba.typeof(a) for a in args)
            if sig in d.overloads:
                continue
            if not cold and d._cache.load_overload(sig, d.targetctx) is None:
                cold = True
                print("compiling the flight kernels (first run) ...", file=out, flush=True)
            d.compile(sig)
    took = time.perf_counter() - t0
    if cold:
        print(f"compiled the flight kernels in {took:.1f} s (cached on disk)", file=out)
    return took
