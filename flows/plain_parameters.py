"""Flows whose parameters are plain JSON values, recorded with the run without importing FastAPI.

Prefect stores a flow run's parameters after passing each through FastAPI's ``jsonable_encoder``, and
imports FastAPI for it: about 0.1 s of a short run, in a process that runs no server. bimlabel's flows
take paths, numbers, strings, None and lists of them; for those the encoder changes nothing but tuples
(into lists), so they are stored as they are. Any other value goes through Prefect's own path.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

from prefect import Flow

HOOK_LISTS = ("on_completion_hooks", "on_failure_hooks", "on_cancellation_hooks", "on_crashed_hooks",
              "on_running_hooks")


def is_plain(value: Any) -> bool:
    """None, bool, int, float, str, or lists, tuples and str-keyed dicts of those."""
    if value is None or isinstance(value, bool | int | float | str):
        return True
    if isinstance(value, list | tuple):
        return all(is_plain(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and is_plain(v) for k, v in value.items())
    return False


def _as_json(value: Any) -> Any:
    if isinstance(value, list | tuple):
        return [_as_json(v) for v in value]
    if isinstance(value, dict):
        return {k: _as_json(v) for k, v in value.items()}
    return value


class PlainParameterFlow(Flow):
    """A Prefect flow whose plain parameters are stored without FastAPI's encoder (same result)."""

    def serialize_parameters(self, parameters: dict[str, Any]) -> dict[str, Any]:
        if all(is_plain(v) for v in parameters.values()):
            return {key: _as_json(value) for key, value in parameters.items()}
        return super().serialize_parameters(parameters)

    def with_options(self, **options) -> PlainParameterFlow:
        """Prefect's with_options builds a plain Flow; the copy keeps this class (it adds no state).
        A new task runner alone (what every run sets) is a shallow copy with that runner: building the
        flow anew derives its parameter schema from the function again, about 50 ms of a short run."""
        if options.keys() == {"task_runner"} and options["task_runner"] is not None:
            runner = options["task_runner"]
            clone = copy.copy(self)
            clone.task_runner = runner() if isinstance(runner, type) else runner
            for hooks in HOOK_LISTS:  # as Prefect's with_options: the copy's hooks are its own lists
                setattr(clone, hooks, list(getattr(self, hooks)))
            return clone
        clone = super().with_options(**options)
        clone.__class__ = PlainParameterFlow
        return clone


def plain_parameter_flow(**options) -> Callable[[Callable], PlainParameterFlow]:
    """Decorator: ``prefect.flow(**options)``, as a PlainParameterFlow."""
    return lambda function: PlainParameterFlow(function, **options)
