"""Tests of tasks.report's page step: report/index.html is written, and a page that cannot be never fails the run."""

import json

from prefect.logging import disable_run_logger

from tasks.report import write_html_page


def test_the_page_is_written_beside_the_run_report(tmp_path):
    (tmp_path / "report").mkdir()
    (tmp_path / "report" / "run.json").write_text(json.dumps({"site": "demo", "observations": []}))
    with disable_run_logger():
        page = write_html_page(str(tmp_path))
    assert page == (tmp_path / "report" / "index.html").absolute() and page.is_absolute()
    assert "bimlabel: site demo" in page.read_text()
    assert page.as_uri().startswith("file:///")


def test_a_page_that_cannot_be_written_is_a_warning_not_a_failure(tmp_path):
    (tmp_path / "report").mkdir()
    (tmp_path / "report" / "run.json").write_text("{not json")
    with disable_run_logger():
        assert write_html_page(str(tmp_path)) is None
    assert not (tmp_path / "report" / "index.html").exists()
