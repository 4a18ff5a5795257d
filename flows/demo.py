"""`bimlabel demo`: make the sample site, run SfM on its photos, label them, validate against the truth."""

from __future__ import annotations

import sys
from pathlib import Path


def run_demo(out: Path, quiet: bool = False, realistic: bool = False) -> tuple[dict, dict]:
    """Returns (the labelling report of the SfM site, the validation summary); writes
    OUT/demo/report/validation.json (and report/index.html with it). The generated site is reused when
    OUT/demo-site is complete. realistic: the site as built (synth.site_world) in OUT/demo-realistic-site,
    labelled into OUT/demo_realistic and validated against the labels of the world itself."""
    from bimlabel_core.dataset.writer import read_dataset
    from bimlabel_core.reports.html_report import write_html_report
    from bimlabel_core.synth.demo_site import DemoSettings, make_demo_site
    from bimlabel_core.validation.report import write_validation_report
    from bimlabel_core.validation.validate import validate_labels
    from flows.label_site import label_site

    out = out.absolute()
    settings = DemoSettings(realistic=realistic)
    site_dir = out / ("demo-realistic-site" if realistic else "demo-site")
    if not (site_dir / "site.toml").is_file() or not (site_dir / "truth.toml").is_file():
        make_demo_site(site_dir, settings)
    truth = label_site(str(site_dir / "truth.toml"), out=str(out))
    report = label_site(str(site_dir / "site.toml"), out=str(out))
    auto = read_dataset(out / report["site"] / "dataset")
    manual = read_dataset(out / truth["site"] / "dataset")
    result = validate_labels(auto, manual)
    folder = out / report["site"] / "report"
    write_validation_report(result, folder, out / report["site"] / "dataset", out / truth["site"] / "dataset",
                            auto=auto, manual=manual)
    try:  # again, now with the p_o / IoU histograms of the validation; the page never fails a run
        write_html_report(out / report["site"])
    except Exception as exc:  # noqa: BLE001 (the demo's files are written; the page is only a view of them)
        print(f"bimlabel demo: warning: report/index.html not rewritten: {type(exc).__name__}: {exc}",
              file=sys.stderr)
    return report, result.summary()
