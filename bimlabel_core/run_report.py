"""The run report of a site: photos, labels per category, failures, per observation."""

from __future__ import annotations


def report_markdown(report: dict) -> str:
    lines = [f"# bimlabel: site {report['site']}", ""]
    lines += ["| observation | photos | labelled photos | labels | failed | skipped (no pose) | cached batches |",
              "|---|---|---|---|---|---|---|"]
    for obs in report["observations"]:
        lines.append(f"| {obs['date']} | {obs['photos']} | {obs['labelled_photos']} | {obs['labels']} | "
                     f"{len(obs['failed'])} | {len(obs['skipped'])} | {obs['cached_batches']}/{obs['batches']} |")
    dataset = report.get("dataset", {})
    if dataset:
        lines += ["", "## Dataset", "", "| split | images | labels |", "|---|---|---|"]
        for split, numbers in dataset.get("splits", {}).items():
            lines.append(f"| {split} | {numbers.get('images', 0)} | {numbers.get('labels', 0)} |")
        per_category = {name: sum(entry["labels"].values())
                        for name, entry in dataset.get("categories", {}).items()}
        if per_category:
            lines += ["", "| category | labels |", "|---|---|"]
            lines += [f"| {name} | {count} |" for name, count in per_category.items()]
    failed = [(obs["date"], name, reason) for obs in report["observations"] for name, reason in obs["failed"]]
    if failed:
        lines += ["", "## Failed photos", ""] + [f"- {d} {n}: {r}" for d, n, r in failed]
    return "\n".join(lines) + "\n"
