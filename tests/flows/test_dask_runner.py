"""`bimlabel label --runner dask`: the photo batches on a real 2-worker Dask cluster, beside the threads."""

import sqlite3

import pytest

from flows.cli import build_parser
from flows.task_runners import check_dask_scheduler, check_runner_options, check_workers_reach_api, is_this_machine
from tests.flows.test_label_site import bimlabel, tree_digest

BATCH = "3"
"""Photos per batch: 16 photos give 6 batches, so both workers get some."""


def completed_batch_runs(prefect_home) -> int:
    """Completed task runs of photo batches in the run database."""
    with sqlite3.connect(prefect_home / "prefect.db") as db:
        return db.execute("SELECT count(*) FROM task_run WHERE name LIKE 'label-demo_truth-%' "
                          "AND state_type = 'COMPLETED'").fetchone()[0]


@pytest.fixture(scope="module")
def thread_run(truth_site, tmp_path_factory):
    out = tmp_path_factory.mktemp("threads")
    result = bimlabel("label", truth_site, "--out", out, "--quiet", "--batch-size", BATCH)
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture(scope="module")
def dask_cluster():
    """A running 2-worker cluster, as a user would start one (its workers know nothing of the run)."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        yield cluster.scheduler_address, client


def test_a_temporary_local_cluster_gives_the_thread_runs_dataset(thread_run, truth_site, private_prefect_home,
                                                                 tmp_path):
    before = completed_batch_runs(private_prefect_home)
    out = tmp_path / "out"
    result = bimlabel("label", truth_site, "--out", out, "--batch-size", BATCH, "--runner", "dask")
    assert result.returncode == 0, result.stderr[-3000:]
    assert tree_digest(out / "demo_truth" / "dataset") == tree_digest(thread_run / "demo_truth" / "dataset")
    assert completed_batch_runs(private_prefect_home) - before == 6  # the workers reported every batch
    # no worker started an API of its own (at most the run's: Prefect logs this for its temporary server)
    assert result.stderr.count("Starting temporary server") <= 1
    assert "Traceback" not in result.stderr


def test_an_existing_cluster_at_an_address_gives_the_same_dataset(thread_run, truth_site, dask_cluster,
                                                                 tmp_path):
    address, client = dask_cluster
    out = tmp_path / "out"
    result = bimlabel("label", truth_site, "--out", out, "--quiet", "--batch-size", BATCH, "--runner", "dask",
                      "--dask-address", address)
    assert result.returncode == 0, result.stderr[-3000:]
    assert tree_digest(out / "demo_truth" / "dataset") == tree_digest(thread_run / "demo_truth" / "dataset")
    renderers = client.run(lambda: __import__("tasks.render", fromlist=["_"]).labelling_state().renderers_held)
    assert len(renderers) == 2 and all(n >= 1 for n in renderers.values())  # both workers rendered batches
    assert all(n <= 4 for n in renderers.values())  # one scene per observation and tie order, not per batch


def test_an_unreachable_dask_address_is_one_line_naming_it_and_exit_2(truth_site, tmp_path):
    address = "tcp://127.0.0.1:9"
    result = bimlabel("label", truth_site, "--out", tmp_path / "out", "--runner", "dask", "--dask-address", address)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and address in lines[0] and "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()


def test_a_scheduler_is_checked_for_its_workers(dask_cluster):
    from distributed import LocalCluster

    assert check_dask_scheduler(dask_cluster[0]) == ("127.0.0.1",)
    with LocalCluster(n_workers=0, processes=False, dashboard_address=":0") as empty:
        with pytest.raises(ValueError, match=f"{empty.scheduler_address} has no workers"):
            check_dask_scheduler(empty.scheduler_address)


def test_an_unknown_runner_is_an_argparse_choices_error(capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(["label", "site.toml", "--runner", "ray"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'ray'" in capsys.readouterr().err


@pytest.mark.parametrize("name, address, workers, message", [
    ("threads", "tcp://127.0.0.1:8786", None, "need --runner dask"),
    ("threads", None, 3, "need --runner dask"),
    ("dask", "tcp://127.0.0.1:8786", 3, "has its own"),
    ("dask", None, 0, "at least 1"),
])
def test_dask_options_that_do_not_go_together_are_refused(name, address, workers, message):
    with pytest.raises(ValueError, match=message):
        check_runner_options(name, address, workers)


def test_dask_options_that_go_together_pass():
    check_runner_options("threads", None, None)
    check_runner_options("dask", None, 4)
    check_runner_options("dask", "tcp://10.0.0.5:8786", None)


def test_loopback_is_this_machine_and_a_documentation_address_is_not():
    assert is_this_machine("127.0.0.1") and is_this_machine("localhost")
    assert not is_this_machine("192.0.2.1")


def test_workers_on_another_machine_need_an_api_they_can_reach():
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings(updates={PREFECT_API_URL: "http://127.0.0.1:4200/api"}):
        check_workers_reach_api("tcp://10.0.0.5:8786", ("127.0.0.1",))
        with pytest.raises(ValueError, match="workers at 192.0.2.1 .* cannot reach the Prefect API on 127.0.0.1"):
            check_workers_reach_api("tcp://192.0.2.1:8786", ("127.0.0.1", "192.0.2.1"))
    with temporary_settings(updates={PREFECT_API_URL: "http://192.0.2.7:4200/api"}):
        check_workers_reach_api("tcp://192.0.2.1:8786", ("192.0.2.1",))
