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


def clash_rows(manifests: list[dict], global_ids: list[str], source_files: list[str]) -> list[dict]:
    """Elements whose surfaces tie along rays (within the tie tolerance: modelled twice, or coincident
    faces), from the sample photos of each observation: who won, who lost, pixels and photos."""
    from bimlabel_core.labels.batch_summary import read_batch_summary

    file_of = dict(zip(global_ids, source_files, strict=True))
    pairs: dict[tuple[str, str, str], list[int]] = {}
    for manifest in manifests:
        for folder in manifest["batches"]:
            for ties in read_batch_summary(folder)["ties"].values():
                for winner, loser, pixels in ties:
                    entry = pairs.setdefault((manifest["date"], winner, loser), [0, 0])
                    entry[0] += pixels
                    entry[1] += 1
    return [{"observation": date, "winner": w, "winner_file": file_of.get(w, ""), "loser": lo,
             "loser_file": file_of.get(lo, ""), "pixels": px, "photos": n}
            for (date, w, lo), (px, n) in sorted(pairs.items(), key=lambda kv: (kv[0][0], -kv[1][0], kv[0][1:]))]


def clashes_markdown(rows: list[dict], limit: int = 50) -> str:
    if not rows:
        return "No depth ties between elements in the sample photos.\n"
    lines = ["| observation | winner | file | loser | file | pixels | photos |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['observation']} | {r['winner']} | {r['winner_file']} | {r['loser']} | {r['loser_file']} | "
              f"{r['pixels']} | {r['photos']} |" for r in rows[:limit]]
    if len(rows) > limit:
        lines.append(f"\n{len(rows) - limit} more pairs in clashes.csv")
    return "\n".join(lines) + "\n"
