"""How the process of a `bimlabel label` or `bimlabel demo` command starts and ends.

Start: glibc's malloc limited to two arenas before any thread starts (the photo threads then share
them; bimlabel_core.runtime.malloc_heap says why).

End: once the command has returned, the process ends with ``os._exit`` from its last exit hook
instead of letting the interpreter tear down every module and object a run loaded (Prefect, numba,
ifcopenshell, pyarrow), which is slow and writes nothing. It is safe because nothing is left to do by
then: ``atexit`` runs its hooks last registered first, and this one is registered before Prefect is
imported, so Prefect's exit hooks (its global event loop's shutdown) and the temporary server's stop
(flows.runtime) have run; Prefect drains its log and event queues even earlier, in
``threading._register_atexit`` hooks (tests/flows/test_prefect_patches.py checks that order).
Without an exit code (an exception on its way out) the exit is left to Python.
"""

from __future__ import annotations

import atexit
import sys

_EXIT_CODE: list[int] = []


def prepare_label_process() -> None:
    """Limit malloc's arenas and register the exit hook: first thing in the process, before Prefect
    is imported and before any thread starts."""
    from bimlabel_core.runtime.malloc_heap import limit_malloc_arenas

    limit_malloc_arenas()
    atexit.register(exit_without_teardown)


def record_exit_code(code: int) -> None:
    """The code the process exits with, once the command has returned it."""
    _EXIT_CODE.append(code)


def exit_without_teardown() -> None:
    """The last exit hook: flush logging and the standard streams, then ``os._exit`` with the recorded
    code; nothing when none was recorded."""
    if not _EXIT_CODE:
        return
    import logging
    import os

    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(_EXIT_CODE[-1])
