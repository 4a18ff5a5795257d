"""The demo site: a concrete frame with a 4D schedule, two observation dates, photos of what stands
on each date, real SfM on them, and a truth site with the true poses to validate against. The realistic
variant (DemoSettings.realistic) photographs the world as built instead (site_world: deviations and
unmodelled occluders, a real camera's effects); its truth site labels that world."""

from __future__ import annotations

import csv
import datetime as dt
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bimlabel_core.bim.ifc_model import read_models
from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.fourd.schedule import element_states, read_schedule_csv
from bimlabel_core.synth.ifc_builder import ModelBuilder, frame_building
from bimlabel_core.synth.photos import PhotoEffects, PhotoRenderer
from bimlabel_core.synth.site_world import WorldSettings, design_guids, occluder_colours, world_building
from bimlabel_core.synth.trajectory import camera_centre, orbit


@dataclass(frozen=True)
class DemoSettings:
    """Size of the demo: photos per date, image size, lens, and how control points are made."""

    dates: tuple[str, ...] = ("2026-04-15", "2026-06-15")
    width: int = 1280
    height: int = 960
    camera_model: str = "OPENCV"
    camera_params: tuple[float, ...] = (1000.0, 1000.0, 640.0, 480.0, -0.08, 0.015, 0.0005, -0.0003)
    photos_per_ring: int = 16
    ring_heights_m: tuple[float, ...] = (1.8, 8.0)
    radius_m: float = 18.0
    gcp_noise_m: float = 0.02
    """GPS-like noise on the camera centres used as control points, metres (1 sigma)."""
    seed: int = 0
    realistic: bool = False
    """Photos of the world as built (site_world: deviations, unmodelled occluders) through a real camera's
    effects, labelled from the design; the truth site labels the world itself."""
    world: WorldSettings = WorldSettings()
    effects: PhotoEffects = PhotoEffects()

    @property
    def site_names(self) -> tuple[str, str]:
        """The names of the site and of its truth site (their output folders)."""
        return ("demo_realistic", "demo_realistic_truth") if self.realistic else ("demo", "demo_truth")


def _phase(name: str) -> tuple[str, str]:
    """(planned_start, planned_finish) of a frame_building element, by its name."""
    if name.startswith("Formwork"):
        return "2026-04-01", "2026-05-10"
    if name == "Slab L1":
        return "2026-03-10", "2026-04-01"
    if name == "Roof":
        return "2026-05-21", "2026-06-01"
    if "1-" in name[:3] or name.startswith(("C1", "B1", "W1")):
        return "2026-04-20", "2026-05-20"
    return "2026-02-01", "2026-03-01"


def make_demo_site(folder: str | Path, settings: DemoSettings = DemoSettings(), run_sfm: bool = True) -> dict:
    """Write the demo site under folder; returns {"site": site.toml, "truth": truth.toml}."""
    import pycolmap

    folder = Path(folder)
    builder = ModelBuilder.new()
    frame_building(builder)
    model_path = builder.write(folder / "model" / "frame.ifc")
    model = read_models([model_path])
    world_path, world, colours = model_path, model, None
    if settings.realistic:  # the world the photos show, outside model/: the site does not read it
        built = world_building(design_guids(builder), settings.world)
        world_path = built.write(folder / "world" / "world.ifc")
        (folder / "world" / "deviations.json").write_text(json.dumps(built.deviations, indent=1, sort_keys=True) + "\n")
        world = read_models([world_path])
        colours = occluder_colours(world.column("name"))
    with open(folder / "schedule.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["GlobalId", "planned_start", "planned_finish", "name"])
        for gid, name in zip(model.column("global_id"), model.column("name"), strict=True):
            writer.writerow([gid, *_phase(name), name])
    schedule = read_schedule_csv(folder / "schedule.csv")
    camera = Camera(settings.camera_model, settings.width, settings.height, np.array(settings.camera_params))
    (x0, y0, _), (x1, y1, _) = model.bbox_m()
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    poses = orbit(centre, settings.radius_m, list(settings.ring_heights_m), settings.photos_per_ring,
                  target_height_m=2.5)
    rng = np.random.default_rng(settings.seed)
    observations, truth_observations = [], []
    for d, date in enumerate(settings.dates):
        states = element_states(world.column("global_id"), world.column("category"), dt.date.fromisoformat(date),
                                schedule)
        photos = PhotoRenderer(_subset(world, states.exists), element_bgr=colours)
        names = [f"{date}_{k:03d}.jpg" for k in range(len(poses))]
        for k, (name, pose) in enumerate(zip(names, poses, strict=True)):
            photos.write(camera, pose, folder / "photos" / date / name,
                         effects=settings.effects if settings.realistic else None,
                         seed=settings.seed * 1_000_003 + d * 1000 + k)
        seen = None
        if settings.realistic:  # the points a perfect SfM would give, for occlusion = "points" without SfM
            from bimlabel_core.synth.surface_points import seen_surface_points

            seen = seen_surface_points(_subset(world, states.exists), camera, names, poses, seed=settings.seed + d)
        truth = write_reconstruction(folder / "truth" / date, camera, names, poses, seen)
        truth_observations.append(_observation(date, truth, "\"identity\"", folder))
        if run_sfm:
            from bimlabel_core.synth.sfm import run_sfm as sfm

            sparse = sfm(folder / "photos" / date, folder / "sfm" / date, camera)
            gcp = _write_gcp(pycolmap, sparse, dict(zip(names, poses, strict=True)), folder / "sfm" / f"{date}_gcp.csv",
                             settings.gcp_noise_m, rng)
            observations.append(_observation(date, sparse, f'{{gcp = "{gcp.relative_to(folder)}"}}', folder))
    name, truth_name = settings.site_names
    site = _write_site(folder / "site.toml", name, observations or truth_observations, model_path.relative_to(folder))
    truth_site = _write_site(folder / "truth.toml", truth_name, truth_observations, world_path.relative_to(folder))
    return {"site": site, "truth": truth_site, "model": model_path, "world": world_path}


def _subset(model, keep: np.ndarray):
    from bimlabel_core.bim.ifc_model import BimModel

    faces = keep[model.face_element]
    return BimModel(model.elements, model.vertices_m, model.faces[faces], model.face_element[faces],
                    model.source_files)


def write_reconstruction(folder: Path, camera: Camera | list[Camera], names: list[str], poses: list[np.ndarray],
                         points: tuple[np.ndarray, list[list[tuple[int, np.ndarray]]]] | None = None) -> Path:
    """A COLMAP text model: one image per name with its pose (SfM frame = BIM frame), all seen by one
    camera, or with a list of cameras each by its own (COLMAP's default without single_camera).
    points: (xyz (n, 3), per point [(image index, pixel)]) as surface_points.seen_surface_points gives them,
    written as points3D with their tracks (error 0.5 px)."""
    import pycolmap

    reconstruction = pycolmap.Reconstruction()
    cameras = camera if isinstance(camera, list) else [camera]
    if len(cameras) not in (1, len(names)):
        raise ValueError(f"write_reconstruction: {len(cameras)} cameras for {len(names)} images")
    for camera_id, each in enumerate(cameras, start=1):
        cam = each.to_pycolmap()
        cam.camera_id = camera_id
        reconstruction.add_camera_with_trivial_rig(cam)
    xyz, views = points if points is not None else (np.zeros((0, 3)), [])
    observed: list[list[tuple[int, np.ndarray]]] = [[] for _ in names]  # per image: (point, pixel)
    for p, seen in enumerate(views):
        for k, pixel in seen:
            observed[k].append((p, pixel))
    for image_id, (name, pose) in enumerate(zip(names, poses, strict=True), start=1):
        image = pycolmap.Image(name=name, camera_id=image_id if len(cameras) > 1 else 1, image_id=image_id,
                               points2D=pycolmap.Point2DList([pycolmap.Point2D(np.asarray(px, np.float64))
                                                              for _, px in observed[image_id - 1]]))
        reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pose))
    slot = {(k, p): i for k, seen in enumerate(observed) for i, (p, _) in enumerate(seen)}
    for p, seen in enumerate(views):
        track = pycolmap.Track()
        for k, _ in seen:
            track.add_element(k + 1, slot[(k, p)])
        point_id = reconstruction.add_point3D(np.asarray(xyz[p], np.float64), track, np.full(3, 128, np.uint8))
        reconstruction.points3D[point_id].error = 0.5
    folder.mkdir(parents=True, exist_ok=True)
    reconstruction.write_text(str(folder))
    return folder


def _write_gcp(pycolmap, sparse: Path, true_poses: dict, path: Path, noise_m: float, rng) -> Path:
    """Control points from the camera centres: SfM position vs the true one with GPS-like noise."""
    reconstruction = pycolmap.Reconstruction(str(sparse))
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["name", "x_sfm", "y_sfm", "z_sfm", "x_world", "y_world", "z_world"])
        for image in sorted(reconstruction.images.values(), key=lambda i: i.name):
            world = camera_centre(true_poses[image.name]) + rng.normal(0.0, noise_m, 3)
            writer.writerow([image.name, *np.round(image.projection_center(), 6), *np.round(world, 6)])
    return path


def _observation(date: str, reconstruction: Path, registration: str, folder: Path) -> str:
    return (f"[[observations]]\ndate = {date}\nimages = \"photos/{date}\"\n"
            f"reconstruction = \"{reconstruction.relative_to(folder)}\"\nregistration = {registration}\n")


def _write_site(path: Path, name: str, observations: list[str], ifc: Path) -> Path:
    """The demo's site file: the template users copy (config/site_template.toml), filled in."""
    from bimlabel_core.config.site_template import fill_site_template

    path.write_text(fill_site_template(name=name, ifc=[ifc.as_posix()], schedule="schedule.csv", min_visible_px=100,
                                       observations="\n".join(observations), comments=False))
    return path
