"""Label a batch of photos of one observation: check each decodes, render, extract labels, write PNGs,
crops, overlays.

A batch is described by a LabelJob (bimlabel_core.labels.label_job); its output is a folder written
atomically: records.json, its summary (bimlabel_core.labels.batch_summary) and per-photo PNGs named by
bimlabel_core.files.output_names, so a rerun with the same inputs reads the folder instead of rendering. A
photo that fails (no pose, a size unlike its camera's, pixels that do not decode) is listed in
records["failed"] with a reason naming it, and nothing is written for it; the others are labelled.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import AbstractContextManager, nullcontext
from functools import partial
from pathlib import Path

import numpy as np

from bimlabel_core.files.atomic_files import write_folder_atomically
from bimlabel_core.files.image_header import check_photo_decodes, image_size, read_photo
from bimlabel_core.files.output_names import crop_prefix, label_png_name, overlay_name
from bimlabel_core.files.parquet_tables import read_parquet
from bimlabel_core.labels.batch_summary import RECORDS_FILE, SUMMARY_FILE, summary_bytes
from bimlabel_core.labels.coco import LabelFilter
from bimlabel_core.labels.element_labels import extract_labels
from bimlabel_core.labels.label_job import LabelJob
from bimlabel_core.labels.labelling_state import LabellingState
from bimlabel_core.labels.occlusion_step import MultiviewOcclusion, PointsOcclusion, occlusion_step
from bimlabel_core.labels.photo_outputs import (
    instance_png_table,
    semantic_png_table,
    write_crops,
    write_label_pngs,
    write_overlay_jpg,
)
from bimlabel_core.runtime.scratch_buffers import ScratchBuffers

UNLABELLED_SEMANTIC = 255
"""Semantic PNG value of pixels showing an element that is there but not labelled (built but not
confirmed, unmapped, or filtered out): an 'ignore' index for training, not background (0)."""
CHECKS_AHEAD = 2
"""Photos of a batch whose decode check is queued ahead of the one being labelled, on the batch's one
check thread: the next photos are checked on another core while one renders."""


def run_label_job(job: LabelJob, out_folder: Path, state: LabellingState) -> dict:
    """Label the photos of `job` into out_folder (atomically); returns its records.json content.
    state: what the process keeps between batches (its models, renderers, photo buffers and slots)."""
    model = state.model(job.model_folder)
    states = read_parquet(job.states_path)
    exists = np.asarray(states.column("exists").to_numpy(zero_copy_only=False), bool)
    labelled = np.asarray(states.column("labelled").to_numpy(zero_copy_only=False), bool)
    if len(exists) != model.num_elements:
        raise ValueError(f"{job.states_path}: {len(exists)} element states for {model.num_elements} elements")
    renderer = state.renderer(job, model, exists)
    poses = state.posed_images(job.cameras_path)
    category_of = model.column("category")
    category_id = np.array([job.categories.index(c) + 1 if c in job.categories else 0 for c in category_of],
                           np.int64)
    labelled = labelled & (category_id > 0)
    semantic_table = np.where(labelled, category_id, UNLABELLED_SEMANTIC).astype(np.int64)
    guid, ifc_class = model.column("global_id"), model.column("ifc_class")
    label_filter = LabelFilter(min_visible_px=job.min_visible_px, min_visib_fract=job.min_visib_fract)
    occlusion = occlusion_step(job, poses)
    records = {"images": [], "failed": []}

    def write(tmp: Path) -> None:
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="decode-check")
        try:
            checks = decode_checks(pool, [Path(job.images_dir) / name for name in job.image_names], CHECKS_AHEAD,
                                   state.check_slots)
            for name, decodes in zip(job.image_names, checks, strict=True):
                with state.photo_slot() as scratch:
                    try:
                        records["images"].append(_label_one(job, name, poses, renderer, labelled, semantic_table,
                                                            category_of, guid, ifc_class, label_filter, tmp,
                                                            state, scratch, decodes, occlusion))
                    except ValueError as exc:
                        records["failed"].append([name, str(exc)])
        finally:
            pool.shutdown(wait=True, cancel_futures=True)  # a batch that stopped early: its queued checks
        (tmp / RECORDS_FILE).write_text(json.dumps(records, sort_keys=True, separators=(",", ":")))
        (tmp / SUMMARY_FILE).write_bytes(summary_bytes(records))

    write_folder_atomically(out_folder, write)
    return records


def decode_checks(pool: ThreadPoolExecutor, photos: Iterable[Path], ahead: int,
                  slots: AbstractContextManager | None = None) -> Iterator[Future[None]]:
    """Per photo, in order, the future of its decode check (image_header.check_photo_decodes), each put
    on `pool` `ahead` photos before it is handed out: a consumer that waits for one photo's result finds
    the next ones already queued. Its result raises the check's ValueError. slots: held by each check
    while it runs (LabellingState.check_slots bounds the checks of all batches at once); None: no bound."""
    check = partial(_check_decodes, slots=nullcontext() if slots is None else slots)
    pending: deque[Future[None]] = deque()
    for photo in photos:
        pending.append(pool.submit(check, photo))
        if len(pending) > ahead:
            yield pending.popleft()
    while pending:
        yield pending.popleft()


def _check_decodes(photo: Path, slots: AbstractContextManager) -> None:
    with slots:
        check_photo_decodes(photo)


def _decorate(job, name, photo, kept, chosen, category_of, guid, tmp: Path) -> None:
    """The overlay and the crops of one photo (the only steps that decode it at full size)."""
    image = read_photo(photo)
    if name in job.overlay_names:
        names = [f"{category_of[e]} {guid[e][:6]}" for e in kept]
        write_overlay_jpg(image, chosen, names, tmp / "overlays" / overlay_name(name))
    if job.crops:  # write_crops names them <stem>_<key>.jpg: the stem is the prefix less its "_"
        write_crops(image, chosen, [category_of[e] for e in kept], tmp, crop_prefix(name)[:-1],
                    [guid[e] for e in kept], margin=job.crop_margin)


def _label_one(job, name, poses, renderer, labelled, semantic_table, category_of, guid, ifc_class,
               label_filter, tmp: Path, state: LabellingState, scratch: ScratchBuffers,
               decodes: Future[None], occlusion: PointsOcclusion | MultiviewOcclusion | None = None) -> dict:
    """One photo's record, its label PNGs written; ValueError naming it when it cannot be labelled.
    decodes: the photo's decode check, waited for after the render and before anything is written.
    occlusion: the step that takes unmodelled occluders out of the render (labels.occlusion_step; None:
    labels as rendered)."""
    if name not in poses:
        raise ValueError(f"{name}: no pose in {job.cameras_path}")
    png_name = label_png_name(name)
    pose = poses[name]
    photo = Path(job.images_dir) / name
    width, height = image_size(photo)
    if (width, height) != (pose.camera.width, pose.camera.height):
        raise ValueError(f"{photo}: the photo is {width} x {height} px but its camera is "
                         f"{pose.camera.width} x {pose.camera.height} px")
    scores = None
    if occlusion is not None:
        with state.compute_slots.slot():
            rendering = renderer.render(pose.camera, pose.cam_from_world, scratch, with_depth=True)
        decodes.result()  # the occluder mask decodes the photo
        index = rendering.element_index
        evidence = occlusion.hide(name, photo, pose, index, rendering.depth_m, renderer, state)
        del rendering
    with state.compute_slots.slot():
        if occlusion is None:
            index = renderer.render(pose.camera, pose.cam_from_world, scratch, with_depth=False).element_index
        labels = extract_labels(index)
        visible_px = {e: label.area_px for e, label in labels.items()}  # every element in the buffer
        wanted = [e for e in sorted(labels) if labelled[e]]
        # full silhouettes (the costly part) only of elements the visible-pixel rule can keep
        sized = [e for e in wanted if label_filter.keeps(labels[e], labels[e].area_px)]
        full = renderer.full_silhouette_px(pose.camera, pose.cam_from_world, sized, job.amodal_margin) \
            if sized else {}
    decodes.result()  # raises the check's ValueError (naming the photo) when its pixels do not decode
    kept = sorted((e for e in sized if label_filter.keeps(labels[e], full[e])), key=lambda e: guid[e])
    if occlusion is not None:
        scores = occlusion.scores(evidence, index, kept)
    table = semantic_table.copy()
    filtered = np.setdiff1d(np.array(wanted, np.int64), np.array(kept, np.int64))
    table[filtered] = UNLABELLED_SEMANTIC
    write_label_pngs(index, [(semantic_png_table(table), tmp / "semantic" / png_name),
                             (instance_png_table({e: k + 1 for k, e in enumerate(kept)}, len(table)),
                              tmp / "instances" / png_name)])
    chosen = [labels[e] for e in kept]
    ties = []
    if name in job.overlay_names:  # the sample photos also list the pixels a depth tie decided
        model = state.model(job.model_folder)
        states = read_parquet(job.states_path)
        exists = np.asarray(states.column("exists").to_numpy(zero_copy_only=False), bool)
        with state.compute_slots.slot():
            other = state.renderer(job, model, exists, reversed_ties=True).render(pose.camera, pose.cam_from_world,
                                                                                  with_depth=False)
        differ = index != other.element_index
        pairs, counts = np.unique(np.stack([index[differ], other.element_index[differ]]),
                                  axis=1, return_counts=True)
        del other, differ
        ties = [[guid[a], guid[b], int(n)] for (a, b), n in zip(pairs.T, counts, strict=True) if a >= 0 and b >= 0]
    if name in job.overlay_names or job.crops:
        with state.decode_slot:
            _decorate(job, name, photo, kept, chosen, category_of, guid, tmp)
    return {
        "name": name, "width": width, "height": height,
        "labels": [{"element": int(e), "ifc_guid": guid[e], "ifc_class": ifc_class[e],
                    "category": category_of[e], "area_px": labels[e].area_px,
                    "bbox_xywh": list(labels[e].bbox_xywh), "counts": labels[e].counts,
                    "px_count_all": int(full[e]), **({} if scores is None else {"score": scores[e]})}
                   for e in kept],
        "visible_px": {guid[e]: int(c) for e, c in sorted(visible_px.items())},
        "ties": ties,
    }
