"""Full-size arrays kept from one photo to the next, so each photo does not fault in fresh memory.

A 20 MP photo needs a few full-frame buffers (the element index, the PNGs' pixel values), 80 MB each
at most. A buffer allocated anew per photo makes the kernel fault in and zero every page of it each
time, which can take as long as the render. A ScratchBuffers holds one array per name and hands it
back while the shape and dtype stay the same.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


class ScratchBuffers:
    """Named arrays reused across calls; one user at a time (not thread-safe).

    An array handed out is valid until the next request for the same name: callers must be done with
    a photo's arrays before the next photo asks for them.
    """

    def __init__(self) -> None:
        self._arrays: dict[str, np.ndarray] = {}

    def array(self, name: str, shape: tuple[int, ...], dtype: npt.DTypeLike) -> np.ndarray:
        """An uninitialised C-contiguous array of that shape and dtype (the same memory as last time
        when they match)."""
        shape, dtype = tuple(int(n) for n in shape), np.dtype(dtype)
        array = self._arrays.get(name)
        if array is None or array.shape != shape or array.dtype != dtype:
            self._arrays.pop(name, None)  # free the old one before allocating its replacement
            array = self._arrays[name] = np.empty(shape, dtype)
        return array

    def clear(self) -> None:
        """Let go of every array (the next request allocates anew)."""
        self._arrays.clear()

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self._arrays.values())
