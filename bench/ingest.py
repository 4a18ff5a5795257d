"""IFC ingestion rate on the federated Schependomlaan model, per geometry kernel, and the cache hit."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from bench.common import write_result
from bimlabel_core.bim.ifc_model import IngestSettings, read_models
from bimlabel_core.bim.model_cache import load_model

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "ifc" / "schependomlaan"
KERNELS = ("hybrid-cgal-simple-opencascade", "opencascade")


def bench_ingest(quick: bool = False) -> Path:
    files = sorted(SHARED.glob("*.ifczip"))
    if not files:
        raise SystemExit(f"{SHARED}: the Schependomlaan files are missing")
    if quick:
        files = [f for f in files if not f.name.startswith("LINDEN")]
    rows = {}
    for kernel in KERNELS:
        start = time.perf_counter()
        model = read_models(files, IngestSettings(geometry_library=kernel))
        seconds = time.perf_counter() - start
        rows[kernel] = {"elements": model.num_elements, "triangles": int(len(model.faces)), "seconds": seconds,
                        "elements_per_s": model.num_elements / seconds}
    with tempfile.TemporaryDirectory() as folder:
        from bimlabel_core.synth.ifc_builder import ModelBuilder, frame_building

        builder = ModelBuilder.new(length_unit="MILLIMETRE")
        frame_building(builder, bays=(12, 8), storeys=6)
        frame = builder.write(Path(folder) / "frame.ifc")
        for kernel in KERNELS:
            start = time.perf_counter()
            model = read_models([frame], IngestSettings(geometry_library=kernel))
            seconds = time.perf_counter() - start
            rows[f"generated_frame/{kernel}"] = {"elements": model.num_elements, "triangles": int(len(model.faces)),
                                                 "seconds": seconds, "elements_per_s": model.num_elements / seconds}
    with tempfile.TemporaryDirectory() as cache:
        load_model(files, IngestSettings(), Path(cache))
        start = time.perf_counter()
        load_model(files, IngestSettings(), Path(cache))
        hit = time.perf_counter() - start
    return write_result("ingest", {"files": [f.name for f in files], "kernels": rows, "cache_hit_s": hit,
                                   "goal": ">= 1000 elements/s, < 1 s on a cache hit"})
