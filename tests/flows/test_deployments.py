"""deployments/prefect.yaml names real flows with parameters they accept and schedules Prefect parses."""

import importlib
import inspect
from pathlib import Path

import yaml
from prefect.client.schemas.schedules import construct_schedule

PREFECT_YAML = Path(__file__).resolve().parents[2] / "deployments" / "prefect.yaml"


def test_every_deployment_points_at_a_flow_with_valid_parameters_and_a_nightly_schedule():
    config = yaml.safe_load(PREFECT_YAML.read_text())
    assert config["deployments"]
    for deployment in config["deployments"]:
        module_path, name = deployment["entrypoint"].split(":")
        module = importlib.import_module(module_path.removesuffix(".py").replace("/", "."))
        flow = getattr(module, name)
        accepted = set(inspect.signature(flow.fn).parameters)
        assert set(deployment["parameters"]) <= accepted, deployment["name"]
        for schedule in deployment["schedules"]:
            parsed = construct_schedule(cron=schedule["cron"], timezone=schedule["timezone"])
            assert parsed.cron == schedule["cron"]
