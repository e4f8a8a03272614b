"""numba for the kernels, or no numba at all: the one place kneectl's code gets it from.

Every jitted function of kneectl is decorated with :func:`njit` from here, and every numba
type a module builds at import comes from :func:`numba_types` behind ``if NUMBA:``. Two
ways to run:

- **with numba** (the default; tests, tools, firmware_sim, the daemon without a build):
  :func:`njit` is ``numba.njit``, and the cycle compiles or loads from numba's cache.
- **without numba**: a daemon that runs the cycle built ahead of time
  (kneectl/daemon/aot.py) calls :func:`without_numba` before it imports anything else of
  kneectl. Then :func:`njit` leaves each function as plain Python: the few the daemon's
  Python side calls at start-up (the trajectory's shape, the controller's arrays) run in
  the interpreter, and the cycle itself runs from the extension. numba's import and its CPU
  target's set-up (0.35-0.5 s and ~0.15 s on a 2-vCPU EPYC, docs/deployment.md) and
  llvmlite's 150 MB of mappings are not paid.

What only numba can run (a libc ``ExternalFunction``, an intrinsic) is a stand-in without
numba that raises :class:`NumbaOnlyError` naming it, so a function that calls it from
Python fails by name instead of returning something wrong.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any, TypeVar, overload

__all__ = [
    "NUMBA",
    "NumbaOnlyError",
    "intrinsic",
    "njit",
    "numba_only",
    "numba_types",
    "typeof",
    "without_numba",
]

NUMBA = True  # False once without_numba() ran, before the kernels' modules were imported

F = TypeVar("F", bound=Callable[..., Any])


class NumbaOnlyError(RuntimeError):
    """Python called, in a process without numba, a function only numba can run."""


# the modules whose import decides NUMBA for good: once one of them is imported with numba,
# turning it off would leave two kinds of the same functions in one process
KERNEL_MODULES = (
    "kneectl.bus.native",
    "kneectl.bus.frames",
    "kneectl.daemon.layout",
    "kneectl.daemon.loop",
    "kneectl.control.kernel",
)


def without_numba() -> None:
    """Run this process's kernels as plain Python and never import numba (the daemon on the
    cycle built ahead of time). Raises RuntimeError when a kernel module or numba is
    imported already: call it first."""
    global NUMBA
    loaded = [name for name in (*KERNEL_MODULES, "numba") if name in sys.modules]
    if loaded:
        raise RuntimeError(
            "kneectl.jit.without_numba() must run before the kernels are imported; "
            f"already imported: {', '.join(loaded)}"
        )
    NUMBA = False


def _numba() -> Any:
    """The numba module (imported on the first call); NumbaOnlyError without numba."""
    if not NUMBA:
        raise NumbaOnlyError("numba is not available: this process runs without numba")
    import numba

    return numba


def numba_types() -> Any:
    """``numba.types``; only where :data:`NUMBA`."""
    return _numba().types


@overload
def njit(fn: F, /) -> F: ...


@overload
def njit(*, signature: Callable[[Any], Any] | None = None, **options: Any) -> Callable[[F], F]: ...


def njit(
    fn: Callable[..., Any] | None = None,
    /,
    *,
    signature: Callable[[Any], Any] | None = None,
    **options: Any,
) -> Any:
    """``numba.njit`` with numba (``@njit`` or ``@njit(cache=True, ...)``); without it, the
    function unchanged. Typed as the function it decorates, for mypy.

    An explicit signature is given as ``signature=lambda t: t.void(...)`` (``t`` is
    numba.types), so that its numba types are built only where numba is."""
    if NUMBA:
        numba = _numba()
        if fn is not None:
            return numba.njit(fn)
        if signature is not None:
            return numba.njit(signature(numba.types), **options)
        return numba.njit(**options)
    return fn if fn is not None else _plain


def _plain(fn: F) -> F:
    return fn


def intrinsic(fn: Callable[..., Any]) -> Any:
    """``numba.extending.intrinsic`` with numba; without it, a function that raises
    NumbaOnlyError (an intrinsic is code generation: Python cannot run it)."""
    if NUMBA:
        _numba()
        from numba.extending import intrinsic as numba_intrinsic

        return numba_intrinsic(fn)
    return numba_only(fn.__name__.lstrip("_"))


def numba_only(name: str) -> Callable[..., Any]:
    """A stand-in, in a process without numba, for something only numba can call."""

    def refuse(*_args: Any, **_kwargs: Any) -> Any:
        raise NumbaOnlyError(
            f"{name} runs inside numba only, and this process runs without numba "
            "(the cycle built ahead of time, kneectl/daemon/aot.py)"
        )

    refuse.__name__ = refuse.__qualname__ = name
    return refuse


def typeof(value: Any) -> Any:
    """``numba.typeof``; only where :data:`NUMBA`."""
    return _numba().typeof(value)
