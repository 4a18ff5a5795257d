"""Plain flow parameters are stored as Prefect's FastAPI encoder would store them, without FastAPI."""

import dataclasses
import math
from pathlib import Path

import pytest
from prefect import Flow

from flows.plain_parameters import PlainParameterFlow
from flows.prefect_patches import is_plain

# Prefect's own encoder imports FastAPI, whose telemetry module imports a deprecated opentelemetry path
pytestmark = pytest.mark.filterwarnings("ignore:The opentelemetry._logs module is deprecated:DeprecationWarning")


def _f(**kwargs):
    return kwargs


PLAIN = {"site_file": "/sites/a/site.toml", "dates": ["2026-04-15", "2026-06-15"], "backend": None,
         "seed": 7, "ratio": 0.25, "flag": True, "categories": ("wall", "slab"), "nested": {"a": [1, (2, 3)]},
         "not_a_number": math.inf, "empty": [], "nothing": {}}


@dataclasses.dataclass
class Spec:
    path: Path
    size: int


@pytest.mark.parametrize("parameters", [PLAIN, {"path": Path("/x/y")}, {"spec": Spec(Path("/a"), 3)},
                                        {"mixed": ["a", Path("/b")]}, {"keys": {1: "one"}}])
def test_parameters_are_stored_as_prefects_own_encoder_stores_them(parameters):
    plain, prefect = PlainParameterFlow(_f, name="plain"), Flow(_f, name="prefect")
    assert plain.serialize_parameters(parameters) == prefect.serialize_parameters(parameters)


def test_what_counts_as_plain():
    assert all(is_plain(v) for v in PLAIN.values())
    assert not any(is_plain(v) for v in (Path("/a"), Spec(Path("/a"), 1), {1: "a"}, [b"bytes"], {"a": {2}}))


def test_a_copy_with_other_options_keeps_the_plain_encoding():
    copy = PlainParameterFlow(_f, name="plain").with_options(name="other", retries=2)
    assert isinstance(copy, PlainParameterFlow) and copy.name == "other" and copy.retries == 2
    assert copy.serialize_parameters(PLAIN) == Flow(_f, name="prefect").serialize_parameters(PLAIN)


def test_a_copy_with_another_task_runner_equals_prefects_own_copy():
    from prefect.task_runners import ThreadPoolTaskRunner

    from flows.prefect_patches import HOOK_LISTS

    original = PlainParameterFlow(_f, name="plain", on_completion=[lambda *a: None])
    runner = ThreadPoolTaskRunner(max_workers=3)
    ours, prefects = original.with_options(task_runner=runner), Flow.with_options(original, task_runner=runner)
    assert isinstance(ours, PlainParameterFlow) and ours.task_runner is runner
    assert set(vars(ours)) == set(vars(prefects))
    for key in vars(prefects):
        if key == "parameters":
            assert ours.parameters.model_dump() == prefects.parameters.model_dump()
        elif key in HOOK_LISTS:
            assert getattr(ours, key) == getattr(prefects, key)
            assert getattr(ours, key) is not getattr(original, key)  # appending to the copy's leaves the original's
        elif key != "task_runner":
            assert getattr(ours, key) == getattr(prefects, key), key
    assert isinstance(original.with_options(task_runner=ThreadPoolTaskRunner).task_runner, ThreadPoolTaskRunner)
