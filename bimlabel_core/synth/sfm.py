"""Real photogrammetry on photos with pycolmap (CPU): SIFT, exhaustive matching, incremental mapping."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from bimlabel_core.cameras.camera_models import Camera


@dataclass(frozen=True)
class SfmSettings:
    """pycolmap options that matter on small synthetic sites."""

    max_num_features: int = 4096
    max_image_size: int = 2000
    num_threads: int = -1
    """-1: all cores."""
    refine_intrinsics: bool = True
    """Let bundle adjustment refine focal length and distortion (starting from the given camera)."""


def run_sfm(image_dir: str | Path, work_dir: str | Path, camera: Camera | None = None,
            settings: SfmSettings = SfmSettings()) -> Path:
    """Reconstruct the photos in image_dir; returns the folder of the largest model (COLMAP binary).

    camera: the lens model and start values shared by all photos (one physical camera); None lets
    COLMAP guess a SIMPLE_RADIAL per image from EXIF-less defaults.
    """
    import pycolmap

    pycolmap.logging.minloglevel = 2  # COLMAP's per-image INFO lines would drown the run's own output
    image_dir, work_dir = Path(image_dir), Path(work_dir)
    if work_dir.exists():
        shutil.rmtree(work_dir)
    (work_dir / "sparse").mkdir(parents=True)
    database = work_dir / "database.db"
    reader = pycolmap.ImageReaderOptions()
    if camera is not None:
        reader.camera_model = camera.model
        reader.camera_params = ",".join(repr(float(v)) for v in camera.params)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = settings.max_image_size
    extraction.num_threads = settings.num_threads
    extraction.sift.max_num_features = settings.max_num_features
    mode = pycolmap.CameraMode.SINGLE if camera is not None else pycolmap.CameraMode.AUTO
    pycolmap.extract_features(database, image_dir, camera_mode=mode, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = settings.num_threads
    pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = settings.num_threads
    options.ba_refine_focal_length = settings.refine_intrinsics
    options.ba_refine_extra_params = settings.refine_intrinsics
    models = pycolmap.incremental_mapping(database, image_dir, work_dir / "sparse", options=options)
    if not models:
        raise ValueError(f"{image_dir}: SfM registered no images (too few features or matches)")
    best = max(models, key=lambda k: models[k].num_reg_images())
    out = work_dir / "sparse" / "model"
    out.mkdir()
    models[best].write(out)
    return out
