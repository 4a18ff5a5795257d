"""Flows whose parameters are plain JSON values, recorded with the run without importing FastAPI.

Prefect stores a flow run's parameters after passing each through FastAPI's ``jsonable_encoder``, and
imports FastAPI for it, in a process that runs no server. bimlabel's flows take paths, numbers,
strings, None and lists of them (prefect_patches.is_plain); those are stored as the encoder would
store them, without it. Any other value goes through Prefect's own path. What this relies on in
Prefect is in flows.prefect_patches (serialize_plain_parameters, copy_flow_with_options).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from prefect import Flow

from flows import prefect_patches


class PlainParameterFlow(Flow):
    """A Prefect flow whose plain parameters are stored without FastAPI's encoder (same result)."""

    def serialize_parameters(self, parameters: dict[str, Any]) -> dict[str, Any]:
        plain = prefect_patches.serialize_plain_parameters(parameters)
        return plain if plain is not None else super().serialize_parameters(parameters)

    def with_options(self, **options) -> PlainParameterFlow:
        """Prefect's with_options, keeping this class; a new task runner alone is a shallow copy
        (prefect_patches.copy_flow_with_options)."""
        return prefect_patches.copy_flow_with_options(self, options)


def plain_parameter_flow(**options) -> Callable[[Callable], PlainParameterFlow]:
    """Decorator: ``prefect.flow(**options)``, as a PlainParameterFlow."""
    return lambda function: PlainParameterFlow(function, **options)
