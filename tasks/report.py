"""The run report: JSON and markdown under OUT/<name>/report, and a Prefect markdown artifact."""

from __future__ import annotations

import json
from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from bimlabel_core.files.atomic_files import write_bytes_atomically
from bimlabel_core.reports.run_report import report_markdown, report_tables


@task(cache_policy=NO_CACHE, task_run_name="visibility")
def write_visibility(model_folder: str, manifests: list[dict], site_out: str) -> list[dict]:
    """Per observation, in how many photos each built element is visible, and whether it was detected
    (the paper's Figure 9): report/visibility/ as Parquet, CSV, markdown and a bar chart."""
    from bimlabel_core.bim.model_cache import read_cached_model
    from bimlabel_core.files.parquet_tables import read_parquet
    from bimlabel_core.reports.visibility_report import (
        observation_visibility,
        write_visibility_report,
        write_visibility_summary,
    )

    model = read_cached_model(Path(model_folder))
    folder = Path(site_out) / "report" / "visibility"
    reports = []
    for manifest in manifests:
        states = read_parquet(Path(site_out) / "cache" / "observations" / manifest["date"] / "states.parquet")
        report = observation_visibility(manifest["date"], model.column("global_id"), model.column("ifc_class"),
                                        model.column("category"), states, manifest["batches"])
        write_visibility_report(report, folder)
        reports.append(report)
    if reports:
        write_visibility_summary(reports, folder)
    return [dict(r.counts, observation=r.observation, detection_data=r.detection_data) for r in reports]


@task(cache_policy=NO_CACHE, task_run_name="clashes")
def write_clashes(model_folder: str, manifests: list[dict], site_out: str) -> int:
    """report/clashes.{csv,md}: element pairs whose surfaces tie along rays in the sample photos (the
    tie rule of [render] prefer / tie_tolerance_m decided them); returns the number of pairs."""
    import csv
    import io

    from bimlabel_core.bim.model_cache import read_cached_model
    from bimlabel_core.reports.run_report import clash_rows, clashes_markdown

    model = read_cached_model(Path(model_folder))
    rows = clash_rows(manifests, model.column("global_id"), model.column("source_file"))
    folder = Path(site_out) / "report"
    folder.mkdir(parents=True, exist_ok=True)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, ["observation", "winner", "winner_file", "loser", "loser_file", "pixels",
                                     "photos"], lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    for name, text in (("clashes.csv", buffer.getvalue()), ("clashes.md", clashes_markdown(rows))):
        write_bytes_atomically(folder / name, text.encode())
    return len(rows)


@task(cache_policy=NO_CACHE, task_run_name="report")
def write_report(report: dict, site_out: str) -> dict:
    """report/run.json and run.md, then report/index.html (the one page to open: charts, validation,
    overlays); Prefect artifacts that link the page."""
    folder = Path(site_out) / "report"
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in (("run.json", json.dumps(report, indent=1, sort_keys=True) + "\n"),
                       ("run.md", report_markdown(report))):
        write_bytes_atomically(folder / name, text.encode())
    page = write_html_page(site_out)
    try:
        from prefect.artifacts import create_link_artifact, create_markdown_artifact, create_table_artifact

        key = f"bimlabel-{report['site'].replace('_', '-')}"
        markdown = report_markdown(report)
        if page is not None:
            markdown += f"\nReport page: [{page.as_uri()}]({page.as_uri()})\n"
        create_markdown_artifact(key=key, markdown=markdown, description="bimlabel run")
        observations, categories = report_tables(report)
        create_table_artifact(key=f"{key}-observations", table=observations,
                              description="photos, labels and failures per observation")
        if categories:
            create_table_artifact(key=f"{key}-categories", table=categories, description="labels per category")
        if page is not None:
            create_link_artifact(key=f"{key}-page", link=page.as_uri(), link_text="report/index.html",
                                 description="the run's report page (a file on the machine that ran it)")
    except Exception:  # an artifact is a courtesy to the UI; the files above are the report
        pass
    return report


def write_html_page(site_out: str) -> Path | None:
    """report/index.html, or None (and a warning) when it cannot be written: the page never fails a run."""
    from bimlabel_core.reports.html_report import write_html_report

    try:
        return write_html_report(Path(site_out).absolute())
    except Exception as exc:  # the run's files are written; the page is only a view of them
        get_run_logger().warning("report/index.html not written: %s: %s", type(exc).__name__, exc)
        return None
