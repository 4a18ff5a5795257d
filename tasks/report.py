"""The run report: JSON and markdown under OUT/<name>/report, and a Prefect markdown artifact."""

from __future__ import annotations

import json
from pathlib import Path

from prefect import task
from prefect.cache_policies import NO_CACHE

from bimlabel_core.run_report import report_markdown


@task(cache_policy=NO_CACHE, task_run_name="report")
def write_report(report: dict, site_out: str) -> dict:
    folder = Path(site_out) / "report"
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in (("run.json", json.dumps(report, indent=1, sort_keys=True) + "\n"),
                       ("run.md", report_markdown(report))):
        tmp = folder / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(folder / name)
    try:
        from prefect.artifacts import create_markdown_artifact

        create_markdown_artifact(key=f"bimlabel-{report['site'].replace('_', '-')}",
                                 markdown=report_markdown(report), description="bimlabel run")
    except Exception:  # an artifact is a courtesy to the UI; the files above are the report
        pass
    return report
