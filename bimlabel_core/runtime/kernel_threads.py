"""A photo's numba kernels in two compiled variants: over all cores, or on the calling thread alone.

One photo in flight runs its kernels on every core. With two photos in flight, each runs them on its
own core, without the GIL: on few cores that keeps the cores busier than splitting each photo into
bands, which balance badly (a view's work is uneven over its rows). Both variants compute the same
thing in the same order per band, so the outputs are the same byte for byte. PhotoComputeSlots decides,
photo by photo, which variant runs.
"""

from __future__ import annotations

import threading
import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

_THREAD = threading.local()
"""Per thread: `one_core`, whether its two-way kernels run their one-core variant (one_core_per_kernel)."""


class TwoWayKernel:
    """Calls the parallel variant, or the one-core variant inside :func:`one_core_per_kernel`."""

    def __init__(self, function: Callable, options: dict[str, Any]):
        import numba

        self.parallel = numba.njit(parallel=True, **options)(function)
        self._function, self._options = function, options
        self._one_core = None
        self._lock = threading.Lock()
        self.__doc__, self.__name__ = function.__doc__, function.__name__

    @property
    def one_core(self):
        """The same code compiled parallel but without the GIL, run inside one_core_per_kernel on one
        thread (numba's thread count is per calling thread). Compiled on first use, then cached on disk
        like the parallel one. It is a parallel compile rather than a serial one because parfors outline
        the loop body into a function of its own, which LLVM optimises better (the silhouette kernel runs
        twice as fast)."""
        if self._one_core is None:
            with self._lock:
                if self._one_core is None:
                    self._one_core = _one_core_copy(self._function, self._options)
        return self._one_core

    def __call__(self, *args):
        kernel = self.one_core if getattr(_THREAD, "one_core", False) else self.parallel
        return kernel(*args)


def two_way_kernel(**options) -> Callable[[Callable], TwoWayKernel]:
    """Decorator: like ``numba.njit(parallel=True, **options)``, plus the one-core variant."""
    return lambda function: TwoWayKernel(function, options)


def _one_core_copy(function: Callable, options: dict[str, Any]):
    import numba

    copy = types.FunctionType(function.__code__, function.__globals__, function.__name__,
                              function.__defaults__, function.__closure__)
    # numba names its cache files by qualname and does not record the parallel flag in them
    copy.__qualname__ = f"{function.__qualname__}__one_core"
    copy.__doc__ = function.__doc__
    return numba.njit(parallel=True, nogil=True, **options)(copy)


@contextmanager
def one_core_per_kernel() -> Iterator[None]:
    """Within the block, this thread's two-way kernels run on one thread, without the GIL."""
    import numba

    previous, threads = getattr(_THREAD, "one_core", False), numba.get_num_threads()
    _THREAD.one_core = True
    numba.set_num_threads(1)  # this thread's launches only
    try:
        yield
    finally:
        numba.set_num_threads(threads)
        _THREAD.one_core = previous


SHARED_UP_TO_CORES = 2
"""Up to this many cores, photos in flight share the cores one each; on more, one photo at a time gets
them all (a photo's bands then balance well enough, and one core per photo would idle the rest)."""


def photos_share_cores() -> bool:
    """Whether photos in flight run their kernels at once, one core each: on up to SHARED_UP_TO_CORES
    cores, and only with a threading layer that takes launches from several threads at once (omp or
    tbb; numba's own workqueue aborts the process on a concurrent launch)."""
    import numba

    if numba.config.NUMBA_NUM_THREADS > SHARED_UP_TO_CORES:
        return False
    numba.get_num_threads()  # starts the threading layer, so that it can be asked for
    return numba.threading_layer() in ("omp", "tbb")


class PhotoComputeSlots:
    """Who gets the cores among the photos of one labelling process (a labels.labelling_state.LabellingState
    holds one)."""

    def __init__(self) -> None:
        self._computing = 0
        """Photos inside slot() where photos share the cores."""
        self._computing_lock = threading.Lock()
        self._all_cores = threading.Lock()
        """Held by the one photo computing where photos do not share the cores."""

    @contextmanager
    def slot(self) -> Iterator[bool]:
        """Around one photo's kernels. Where photos_share_cores(): all cores when no other photo is
        computing, else one core (both run at once). Elsewhere: one photo at a time, all cores. Yields
        whether this photo got all cores. (Parallel variants hold the GIL while they run, so two of them
        never run at once.)"""
        if not photos_share_cores():
            with self._all_cores:
                yield True
            return
        with self._computing_lock:
            alone = self._computing == 0
            self._computing += 1
        try:
            if alone:
                yield True
            else:
                with one_core_per_kernel():
                    yield False
        finally:
            with self._computing_lock:
                self._computing -= 1
