"""`make bench`: every benchmark, then one markdown table (bench/results/RESULTS.md)."""

from __future__ import annotations

import argparse
import json
import traceback

from bench.common import RESULTS

BENCHES = {
    "render": "bench.render:bench_render",
    "label_png": "bench.label_png:bench_label_png",
    "decode_check": "bench.decode_check:bench_decode_check",
    "dataset_memory": "bench.dataset_memory:bench_dataset_memory",
    "ingest": "bench.ingest:bench_ingest",
    "scaling": "bench.scaling:bench_scaling",
    "prefect_overhead": "bench.prefect_overhead:bench_prefect_overhead",
    "startup": "bench.startup:bench_startup",
    "dask": "bench.dask_runner:bench_dask_runner",
    "camera_per_photo": "bench.camera_per_photo:bench_camera_per_photo",
    "accuracy": "bench.accuracy:bench_accuracy",
    "realistic_site": "bench.realistic_site:bench_realistic_site",
    "occlusion_cost": "bench.occlusion_cost:bench_occlusion_cost",
    "clean_options": "bench.clean_options:bench_clean_options",
    "pipeline": "bench.pipeline:bench_pipeline",
}
"""name -> module:function, run in this order (the longest last)."""


def main() -> int:
    import importlib

    benches = {}
    for name, target in BENCHES.items():
        module, function = target.split(":")
        benches[name] = lambda quick, m=module, f=function: getattr(importlib.import_module(m), f)(quick=quick)
    parser = argparse.ArgumentParser(prog="python -m bench.run")
    parser.add_argument("--only", action="append", choices=sorted(benches), help="run only these")
    parser.add_argument("--quick", action="store_true", help="smaller variants, fewer repeats")
    args = parser.parse_args()
    failed = []
    for name in args.only or list(benches):
        print(f"== {name}", flush=True)
        try:
            benches[name](quick=args.quick)
        except Exception:
            traceback.print_exc()
            failed.append(name)
    write_table()
    print((RESULTS / "RESULTS.md").read_text())
    return 1 if failed else 0


def _rows(prefix: str, value, out: list) -> None:
    if isinstance(value, dict):
        for key, sub in value.items():
            _rows(f"{prefix}.{key}" if prefix else key, sub, out)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        out.append((prefix, f"{value:.4g}" if isinstance(value, float) else str(value)))
    elif isinstance(value, str):
        out.append((prefix, value))


def write_table() -> None:
    lines = ["# Benchmark results", "", "| benchmark | figure | value |", "|---|---|---|"]
    for path in sorted(RESULTS.glob("*.json")):
        rows: list = []
        _rows("", json.loads(path.read_text()), rows)
        lines += [f"| {path.stem} | {key} | {value} |" for key, value in rows]
    (RESULTS / "RESULTS.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
