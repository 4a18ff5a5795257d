"""Numba's one-off start in a process, done ahead of the first kernel when there is time to spare.

The first kernel a process compiles or loads from numba's cache makes numba load its typing and
lowering registries (among them scipy.linalg, imported to find a BLAS), which takes most of a second.
A run that waits for its Prefect server to start does this while it waits (flows.runtime), so that its
first photo does not.
"""

from __future__ import annotations

import numba


@numba.njit(cache=True)
def _first_kernel(x):
    return x + 1


def start_numba() -> None:
    """Load numba's registries now (a no-op after the first call in a process)."""
    _first_kernel(1)
