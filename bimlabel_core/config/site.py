"""The site file (CONTRACT.md, "Site file (TOML)") as typed, validated, frozen records.

Every error is a ValueError that starts with the site file's path and names the key that is wrong,
e.g. ``site.toml: observations[2].date: 'June' is not a date (expected YYYY-MM-DD)``. Local paths are
resolved against the site file's folder; URLs (``smb://``, ``sftp://``, ``s3://``, ``file://``) are
kept as written. Secrets never come from the file: an option of a ``[storage.<protocol>]`` table
(at any depth) whose name contains one of :data:`SECRET_WORDS` is refused, and ``<option>_env =
"VAR"`` names the environment variable holding it, which :func:`bimlabel_core.storage.options.storage_options_for`
reads at the same depth.
"""

from __future__ import annotations

import datetime as dt
import difflib
import math
import os
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal, get_args
from urllib.parse import urlsplit

URL_SCHEMES = ("smb", "sftp", "s3", "file")
"""fsspec protocols a location may use; anything else without ``://`` is a local path."""
SECRET_WORDS = ("password", "passphrase", "secret", "token", "key")
"""A storage option whose name contains one of these (any case, any depth) is a secret: refused in the
file (write ``<option>_env = "VARIABLE"`` instead), never logged. A true/false value is not a secret
(paramiko's ``look_for_keys = false``)."""
NOT_SECRET_OPTIONS = ("host_key_policy",)
"""Options whose names contain a secret word but whose values are not secrets (fsspec SFTP's policy for
unknown host keys: "auto_add", "warning" or "reject")."""
ENV_SUFFIX = "_env"
NAME_PATTERN = re.compile(r"[a-z0-9_-]+")
ENV_NAME_PATTERN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_URL_PATTERN = re.compile(r"([A-Za-z][A-Za-z0-9+.-]*)://")
_DATE_PATTERN = re.compile(r"\d{4}-\d{2}-\d{2}")

SegmentationFormat = Literal["rle", "polygon", "polygon_pycocotools"]
Occlusion = Literal["none", "points", "multiview"]
PoseRefinement = Literal["none", "icp"]
"""How an annotation's mask is written: compressed RLE (the contract's) or polygons."""
SplitBy = Literal["image", "observation"]
"""What a split places: each photo on its own, or all photos of an observation date together."""
PhotoPlacement = Literal["copy", "symlink"]
"""How the dataset holds the user's photos (never a hard link)."""
RegistrationMethod = Literal["identity", "gcp", "matrix", "ifc_map_conversion", "gps"]
"""How an observation's SfM frame is mapped to the BIM frame."""
SPLITS = ("train", "val", "test")
"""The dataset's splits, in the order of ``[split] ratios`` (and of ``split_indices``' 0, 1, 2)."""


def is_url(location: str) -> bool:
    """True for ``scheme://...`` locations, False for local paths."""
    return _URL_PATTERN.match(location) is not None


def is_secret_option(name: str) -> bool:
    """True for a storage option name that holds a secret (contains one of SECRET_WORDS, any case, and is
    not one of NOT_SECRET_OPTIONS)."""
    lowered = name.lower()
    return lowered not in NOT_SECRET_OPTIONS and any(word in lowered for word in SECRET_WORDS)


def protocol_of(location: str) -> str:
    """The fsspec protocol of a location: its URL scheme (lower case), 'file' for a local path."""
    match = _URL_PATTERN.match(location)
    return match.group(1).lower() if match else "file"


@dataclass(frozen=True)
class RegistrationSpec:
    """An observation's ``registration``, validated (the site file's forms are parsed here only); what
    :func:`bimlabel_core.cameras.registration.registration_from_spec` resolves."""

    method: RegistrationMethod
    """'identity', 'gcp' (control points), 'matrix' (a given world_from_sfm), 'ifc_map_conversion' or 'gps'
    (camera centres against the photos' EXIF GPS through the IFC's georeferencing)."""
    gcp: str | None = None
    """Absolute path of the control-point CSV (method 'gcp'), columns as in ``registration.GCP_COLUMNS``."""
    world_from_sfm: tuple[tuple[float, ...], ...] | None = None
    """4x4 similarity, rows, SfM units -> BIM frame in metres (method 'matrix'); checked to be one."""
    tolerance_m: float | None = None
    """Method 'gps': a photo's GPS position farther than this from its camera centre is an outlier, m
    (:data:`GPS_TOLERANCE_M` unless the site file gives one)."""

    def __post_init__(self) -> None:
        if self.method not in get_args(RegistrationMethod):
            raise ValueError(f"registration method {self.method!r} is not known")
        if (self.method == "gcp") != (self.gcp is not None):
            raise ValueError(f"registration {self.method!r}: a control-point file goes with method 'gcp' only")
        if (self.method == "matrix") != (self.world_from_sfm is not None):
            raise ValueError(f"registration {self.method!r}: a world_from_sfm matrix goes with method 'matrix' only")
        if self.tolerance_m is not None and (self.method != "gps" or not self.tolerance_m > 0):
            raise ValueError(f"registration {self.method!r}: tolerance_m goes with method 'gps' only, and is > 0")


@dataclass(frozen=True)
class Observation:
    """One ``[[observations]]`` table: the photos of one day and their reconstruction."""

    date: dt.date
    """Observation day; unique within a site."""
    images: str
    """Folder of the photos (absolute local path or URL), named as in the reconstruction."""
    reconstruction: str
    """COLMAP model folder (binary or text), or an OpenSfM / Metashape / nerfstudio file
    (cameras.pose_files); absolute local path or URL."""
    registration: RegistrationSpec
    """How SfM coordinates map to the BIM frame."""
    as_built: str | None = None
    """Optional ``GlobalId,status`` table (absolute local path or URL), or "computed": detect built
    elements from the reconstruction's points (fourd.detection.detect_as_built)."""


@dataclass(frozen=True)
class StorageConfig:
    """One ``[storage.<protocol>]`` table: fsspec options for that protocol, secrets by variable name."""

    protocol: str
    """One of URL_SCHEMES."""
    options: Mapping[str, Any] = field(default_factory=dict)
    """Plain fsspec options (host, port, username, timeout, ...), nested tables as read-only mappings
    (``client_kwargs``); never a secret."""
    secret_env: Mapping[str, str] = field(default_factory=dict)
    """Dotted option path -> environment variable holding its value, e.g. {'password':
    'BIMLABEL_SMB_PASSWORD', 'client_kwargs.aws_secret_access_key': 'AWS_SECRET'}."""


@dataclass(frozen=True)
class LabelSettings:
    """``[labels]``: which projected elements become annotations."""

    min_visible_px: int = 100
    """An element needs at least this many visible pixels (``px_count_visib``) to be labelled."""
    min_visib_fract: float = 0.0
    """...and at least this ``visib_fract`` (visible / full projected pixels, in and outside the frame)."""
    segmentation_format: SegmentationFormat = "rle"
    """'rle' (compressed RLE, the contract's default), 'polygon' (a polygon per part through its boundary
    pixels' centres, which cv2.fillPoly fills back to the mask: ultralytics, supervision) or
    'polygon_pycocotools' (around the pixels' corners, which pycocotools fills back to the mask: Detectron2,
    MMDetection); a mask with a hole stays RLE either way."""
    crops: bool = False
    """Also write a classification crop per label (OUT/<name>/crops/<category>/); decodes every photo."""
    occlusion: Occlusion = "none"
    """Leave out of every label the pixels where something the BIM does not hold stands in front of the
    element: 'points' finds it from the reconstruction's points that lie in front of the rendered BIM
    surface, grown into masks along the photo's edges (decodes every photo, at most 1024 px wide);
    'multiview' compares each photo with up to 4 neighbouring photos through the BIM surface
    (labels.multiview_occlusion: decodes them at most 800 px wide and renders their depth small);
    'none' leaves labels as rendered. Both give each annotation a ``score``."""


@dataclass(frozen=True)
class PoseSettings:
    """``[poses]``: what is done to each observation's registered poses."""

    refine: PoseRefinement = "none"
    """'icp': the registration is refined by trimmed point-to-plane ICP of the reconstruction's points
    against the BIM surface (cameras.pose_refinement), bounded, and applied only where it brings the
    points closer to the surface; reported in registration.json. 'none': the registration as it is."""


@dataclass(frozen=True)
class SplitSettings:
    """``[split]``: how images are divided into train, val and test."""

    ratios: tuple[float, float, float] = (0.8, 0.1, 0.1)
    """Shares of train, val and test; each in [0, 1], summing to 1."""
    split_by: SplitBy = "image"
    """'image' (each photo on its own) or 'observation' (all photos of a date stay in one split, which
    keeps near-identical neighbouring photos out of different splits; needs several observations)."""
    seed: int = 0
    """Seed of the split (the command line's --seed can override it)."""


RENDER_BACKENDS = ("numba", "opengl", "reference")
"""The renderer backends a site file (and the command line) may name; ``bimlabel_core.render.BACKENDS``
maps each to its class."""


@dataclass(frozen=True)
class RenderSettings:
    """``[render]``: the renderer and how photos are grouped into tasks."""

    backend: str = "numba"
    """Renderer backend by name, one of :data:`RENDER_BACKENDS`."""
    batch_size: int = 16
    """Photos rendered per task; larger batches mean fewer, longer tasks."""
    prefer: tuple[str, ...] = ()
    """IFC file names whose elements win depth ties first (in this order), then the site's `ifc` order:
    for elements modelled twice in federated models (e.g. window frames in two trades' files)."""
    tie_tolerance_m: float = 0.001
    """Copies of one element in two files (render.depth_ties.copy_groups) whose surfaces lie within this
    distance of each other are a tie, decided by `prefer` / file order, so the label cannot flip between
    them under a tiny pose change; metres. Distinct elements are ordered by exact depth."""


@dataclass(frozen=True)
class DatasetConfig:
    """``[dataset]``: how the dataset folder is made."""

    photos: PhotoPlacement = "copy"
    """How ``dataset/images/`` gets the user's photos: 'copy' (a copy-on-write clone where the file
    system has one, else a plain copy) or 'symlink' (a link to the photo where it lies; the dataset
    then depends on that folder). Never a hard link: editing the dataset must not edit the photos."""
    yolo: bool = False
    """Also write ``OUT/<name>/yolo/``: data.yaml, images (linked to the dataset's) and labels in the
    Ultralytics segment format, class ids from 0 in the COCO files' category order."""
    keep_empty_categories: bool = False
    """List in the COCO files (and YOLO's names) the categories no annotation of the dataset has; by
    default they are left out (COCOeval scores an empty category -1). Ids stay those of
    ``dataset/category_ids.json`` either way."""


MIB = 1 << 20


@dataclass(frozen=True)
class ModelConfig:
    """``[model]``: limits on reading the IFC files."""

    ifczip_max_bytes: int = 4096 * MIB
    """An .ifczip member expanding beyond this many bytes is refused (site file: ``ifczip_max_mb``, MiB)."""
    ifczip_max_ratio: float = 200.0
    """...nor one whose expanded size exceeds this multiple of its compressed size (a zip bomb)."""


@dataclass(frozen=True)
class CacheSettings:
    """``[cache]``: the model cache that every run of the user shares (bimlabel_core.files.user_cache)."""

    folder: str | None = None
    """The user cache folder, an absolute local path (the models go in ``<folder>/models/``); None: the
    environment's ``BIMLABEL_CACHE_DIR``, else the platform's user cache folder
    (``platformdirs.user_cache_dir("bimlabel")``, on Linux ``$XDG_CACHE_HOME/bimlabel`` or ``~/.cache/bimlabel``)."""
    size_limit_gb: float = 20.0
    """The most the model cache holds, GB (10^9 bytes); beyond it, writing a new model removes the least
    recently used ones that no run is using."""

    @property
    def size_limit_bytes(self) -> int:
        return int(self.size_limit_gb * 1e9)


@dataclass(frozen=True)
class Site:
    """A whole site file, validated."""

    path: Path
    """The site file, absolute."""
    name: str
    """Site name, [a-z0-9_-]+; the output folder ``OUT/<name>/``."""
    ifc: tuple[str, ...]
    """One or more IFC/ifczip files (absolute local paths or URLs) forming one model."""
    observations: tuple[Observation, ...]
    """In the order of the file; at least one, dates unique."""
    schedule: str | None = None
    """Optional schedule CSV; None: the IFC's own 4D data, else everything is due."""
    categories: str | None = None
    """Optional category mapping TOML; None: the default mapping."""
    storage: Mapping[str, StorageConfig] = field(default_factory=dict)
    """Protocol -> its ``[storage.<protocol>]`` table."""
    labels: LabelSettings = LabelSettings()
    poses: PoseSettings = PoseSettings()
    split: SplitSettings = SplitSettings()
    render: RenderSettings = RenderSettings()
    dataset: DatasetConfig = DatasetConfig()
    """``[dataset]``: how the dataset folder gets the photos."""
    model: ModelConfig = ModelConfig()
    """``[model]``: limits on reading the IFC files."""
    cache: CacheSettings = CacheSettings()
    """``[cache]``: where the user's model cache lies and how much it may hold."""

    @property
    def base_dir(self) -> Path:
        """The folder relative paths in the file were resolved against."""
        return self.path.parent

    def observations_for(self, dates: Sequence[str | dt.date] | None = None) -> tuple[Observation, ...]:
        """The observations of the given dates (YYYY-MM-DD), in file order; all of them for None."""
        if dates is None:
            return self.observations
        wanted = set()
        for value in dates:
            day = _parse_date(value)
            if day is None:
                raise ValueError(f"{self.path}: date {value!r} is not a date (expected YYYY-MM-DD)")
            if all(obs.date != day for obs in self.observations):
                known = ", ".join(obs.date.isoformat() for obs in self.observations)
                raise ValueError(f"{self.path}: date {day.isoformat()} is not an observation of this site "
                                 f"(observations: {known})")
            wanted.add(day)
        return tuple(obs for obs in self.observations if obs.date in wanted)


TOP_LEVEL_KEYS = ("name", "ifc", "schedule", "categories", "storage", "observations", "labels", "split",
                  "render", "dataset", "model", "cache", "poses")
CACHE_KEYS = ("folder", "size_limit_gb")
DATASET_KEYS = ("photos", "yolo", "keep_empty_categories")
MODEL_KEYS = ("ifczip_max_mb", "ifczip_max_ratio")
OBSERVATION_KEYS = ("date", "images", "reconstruction", "as_built", "registration")


def read_site(path: str | os.PathLike[str]) -> Site:
    """Read and validate a site file; ValueError naming the file and the key for anything wrong."""
    path = Path(path).absolute()
    try:
        with path.open("rb") as stream:
            data = tomllib.load(stream)
    except FileNotFoundError:
        raise ValueError(f"{path}: site file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the site file: {exc.strerror or exc}") from None
    ctx = _Context(path, path.parent)
    ctx.check_keys(data, "", TOP_LEVEL_KEYS, required=("name", "ifc", "observations"))

    name = data["name"]
    if not isinstance(name, str) or NAME_PATTERN.fullmatch(name) is None:
        raise ctx.error("name", f"{name!r} must match [a-z0-9_-]+ (lower-case letters, digits, _ and -)")
    ifc_value = data["ifc"]
    ifc_list = [ifc_value] if isinstance(ifc_value, str) else ifc_value
    if not isinstance(ifc_list, list) or not ifc_list:
        raise ctx.error("ifc", f"expected one or more IFC paths or URLs, got {ifc_value!r}")
    ifc = tuple(ctx.location(item, f"ifc[{i}]") for i, item in enumerate(ifc_list))
    for i, location in enumerate(ifc):
        if location in ifc[:i]:
            raise ctx.error(f"ifc[{i}]", f"{ifc_list[i]!r} is listed twice")

    return Site(
        path=path,
        name=name,
        ifc=ifc,
        observations=_observations(ctx, data["observations"]),
        schedule=ctx.optional_location(data, "schedule"),
        categories=ctx.optional_location(data, "categories"),
        storage=MappingProxyType(_storage(ctx, data.get("storage", {}))),
        labels=_labels(ctx, data.get("labels", {})),
        poses=_poses(ctx, data.get("poses", {})),
        split=_split(ctx, data.get("split", {})),
        render=_render(ctx, data.get("render", {})),
        dataset=_dataset(ctx, data.get("dataset", {})),
        model=_model(ctx, data.get("model", {})),
        cache=_cache(ctx, data.get("cache", {})),
    )


@dataclass(frozen=True)
class _Context:
    path: Path
    base_dir: Path

    def error(self, key: str, message: str) -> ValueError:
        return ValueError(f"{self.path}: {key}: {message}")

    def check_keys(self, table: Any, key: str, allowed: Sequence[str], required: Sequence[str] = ()) -> None:
        if not isinstance(table, dict):
            raise self.error(key or "(top level)", f"expected a table, got {table!r}")
        for name in table:
            if name not in allowed:
                close = difflib.get_close_matches(name, allowed, n=1)
                hint = f"did you mean {close[0]!r}? " if close else ""
                expected = ", ".join(allowed)
                raise self.error(_join(key, name), f"unknown key ({hint}expected one of {expected})")
        for name in required:
            if name not in table:
                raise self.error(_join(key, name), "is missing (required)")

    def location(self, value: Any, key: str) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.error(key, f"expected a path or URL, got {value!r}")
        match = _URL_PATTERN.match(value)
        if match is None:
            return os.path.normpath(self.base_dir / Path(value).expanduser())
        scheme = match.group(1).lower()
        if scheme not in URL_SCHEMES:
            raise self.error(key, f"URL scheme {scheme!r} is not supported (use {', '.join(URL_SCHEMES)})")
        if urlsplit(value).password is not None:
            raise self.error(key, f"the URL contains a password; remove it and set password_env in "
                                  f"[storage.{scheme}] to the environment variable that holds it")
        return value

    def optional_location(self, table: Mapping[str, Any], key: str, prefix: str = "") -> str | None:
        return self.location(table[key], _join(prefix, key)) if key in table else None


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _parse_date(value: Any) -> dt.date | None:
    if isinstance(value, dt.datetime):
        return None
    if isinstance(value, dt.date):
        return value
    if isinstance(value, str) and _DATE_PATTERN.fullmatch(value):
        try:
            return dt.date.fromisoformat(value)
        except ValueError:
            return None
    return None


def _observations(ctx: _Context, value: Any) -> tuple[Observation, ...]:
    if not isinstance(value, list) or not value:
        raise ctx.error("observations", "expected one or more [[observations]] tables")
    observations: list[Observation] = []
    for i, table in enumerate(value):
        key = f"observations[{i}]"
        ctx.check_keys(table, key, OBSERVATION_KEYS, required=("date", "images", "reconstruction",
                                                                "registration"))
        day = _parse_date(table["date"])
        if day is None:
            raise ctx.error(f"{key}.date", f"{table['date']!r} is not a date (expected YYYY-MM-DD)")
        for j, earlier in enumerate(observations):
            if earlier.date == day:
                raise ctx.error(f"{key}.date", f"{day.isoformat()} is already the date of observations[{j}]")
        observations.append(Observation(
            date=day,
            images=ctx.location(table["images"], f"{key}.images"),
            reconstruction=ctx.location(table["reconstruction"], f"{key}.reconstruction"),
            registration=_registration(ctx, table["registration"], f"{key}.registration"),
            as_built=(COMPUTED if table.get("as_built") == COMPUTED
                      else ctx.optional_location(table, "as_built", key)),
        ))
    return tuple(observations)


COMPUTED = "computed"
"""`as_built = "computed"`: detect built elements from the reconstruction's points (fourd.detection)."""

REGISTRATION_FORMS = ("'identity', {gcp = \"gcp.csv\"}, {world_from_sfm = [[4x4]]}, "
                      "{ifc_map_conversion = true} or {gps = \"exif\"} (optionally with tolerance_m = 0.2)")

GPS_TOLERANCE_M = 0.2
"""`{gps = "exif"}`: a photo's GPS position farther than this from its camera centre is an outlier, m. An RTK
drone's fixes lie within a few centimetres; a phone's or a plain drone's several metres off want a
larger `tolerance_m`."""


def _registration(ctx: _Context, value: Any, key: str) -> RegistrationSpec:
    if value == "identity":
        return RegistrationSpec("identity")
    if isinstance(value, dict) and "gps" in value and set(value) <= {"gps", "tolerance_m"}:
        if value["gps"] != "exif":
            raise ctx.error(f"{key}.gps", f"{value['gps']!r} is not understood; the GPS positions come from \"exif\"")
        tolerance = value.get("tolerance_m", GPS_TOLERANCE_M)
        if not _is_number(tolerance) or not math.isfinite(tolerance) or tolerance <= 0:
            raise ctx.error(f"{key}.tolerance_m", f"expected a positive number of metres, got {tolerance!r}")
        return RegistrationSpec("gps", tolerance_m=float(tolerance))
    if isinstance(value, dict) and len(value) == 1:
        ((name, arg),) = value.items()
        if name == "gcp":
            gcp = ctx.location(arg, f"{key}.gcp")
            if is_url(gcp):
                raise ctx.error(f"{key}.gcp", f"{arg!r}: control points must be a local file")
            return RegistrationSpec("gcp", gcp=gcp)
        if name == "world_from_sfm":
            return RegistrationSpec("matrix", world_from_sfm=_matrix(ctx, arg, f"{key}.world_from_sfm"))
        if name == "ifc_map_conversion" and arg is True:
            return RegistrationSpec("ifc_map_conversion")
    raise ctx.error(key, f"{value!r} is not understood; expected {REGISTRATION_FORMS}")


def _matrix(ctx: _Context, value: Any, key: str) -> tuple[tuple[float, ...], ...]:
    from bimlabel_core.geometry.similarity import decompose_similarity  # numpy: only for a site with a matrix

    rows = value if isinstance(value, list) else []
    if len(rows) != 4 or not all(isinstance(row, list) and len(row) == 4 for row in rows):
        shape = f"{len(rows)} rows" if rows else repr(value)
        raise ctx.error(key, f"expected a 4x4 matrix (4 rows of 4 numbers), got {shape}: {value!r}")
    if not all(_is_number(x) and math.isfinite(x) for row in rows for x in row):
        raise ctx.error(key, f"expected finite numbers, got {value!r}")
    decompose_similarity(rows, what=f"{ctx.path}: {key}")
    return tuple(tuple(float(x) for x in row) for row in rows)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _storage(ctx: _Context, value: Any) -> dict[str, StorageConfig]:
    ctx.check_keys(value, "storage", URL_SCHEMES)
    storage: dict[str, StorageConfig] = {}
    for protocol, table in value.items():
        key = f"storage.{protocol}"
        if not isinstance(table, dict):
            raise ctx.error(key, f"expected a table of fsspec options, got {table!r}")
        secret_env: dict[str, str] = {}
        options = _storage_table(ctx, table, key, (), secret_env, inside_secret=False)
        storage[protocol] = StorageConfig(protocol, options, MappingProxyType(secret_env))
    return storage


def _storage_table(ctx: _Context, table: dict[str, Any], key: str, path: tuple[str, ...],
                   secret_env: dict[str, str], inside_secret: bool) -> Mapping[str, Any]:
    """The plain options of one (nested) storage table; its ``<name>_env`` entries go to `secret_env`
    under their dotted path. A secret-looking name (or any value inside a table of one) is refused."""
    options: dict[str, Any] = {}
    env_names: list[str] = []
    for name, option in table.items():
        dotted = f"{key}.{name}"
        if "." in name or not name:
            raise ctx.error(dotted, "an option name must not be empty or contain '.'")
        if name.endswith(ENV_SUFFIX) and len(name) > len(ENV_SUFFIX):
            if not isinstance(option, str) or ENV_NAME_PATTERN.fullmatch(option) is None:
                raise ctx.error(dotted, f"expected an environment variable name, got {option!r}")
            secret_env[".".join((*path, name[:-len(ENV_SUFFIX)]))] = option
            env_names.append(name[:-len(ENV_SUFFIX)])
        elif isinstance(option, dict):
            options[name] = _storage_table(ctx, option, dotted, (*path, name), secret_env,
                                           inside_secret or is_secret_option(name))
        elif (inside_secret or is_secret_option(name)) and not isinstance(option, bool):
            raise ctx.error(dotted, f"secrets are not read from the site file; write {name}{ENV_SUFFIX} "
                                    "= \"VARIABLE\" and set that environment variable")
        else:
            if isinstance(option, list):
                _refuse_secrets_in_list(ctx, option, dotted)
            options[name] = option
    for name in env_names:
        if name in options:
            raise ctx.error(f"{key}.{name}", f"given both directly and as {name}{ENV_SUFFIX}; keep one")
    return MappingProxyType(options)


def _refuse_secrets_in_list(ctx: _Context, items: list, key: str) -> None:
    """Tables inside an array of storage options may not hold secrets either (no ``_env`` there)."""
    for i, item in enumerate(items):
        where = f"{key}[{i}]"
        if isinstance(item, list):
            _refuse_secrets_in_list(ctx, item, where)
        elif isinstance(item, dict):
            for name, value in item.items():
                if is_secret_option(str(name)) and not isinstance(value, bool):
                    raise ctx.error(f"{where}.{name}", "secrets are not read from the site file, and an array "
                                                       "of tables cannot name an environment variable")
                if isinstance(value, dict | list):
                    _refuse_secrets_in_list(ctx, [value] if isinstance(value, dict) else value, f"{where}.{name}")


def _poses(ctx: _Context, value: Any) -> PoseSettings:
    ctx.check_keys(value, "poses", ("refine",))
    return PoseSettings(refine=_choice(ctx, value, "poses", "refine", PoseSettings.refine, get_args(PoseRefinement)))


def _dataset(ctx: _Context, value: Any) -> DatasetConfig:
    ctx.check_keys(value, "dataset", DATASET_KEYS)
    return DatasetConfig(
        photos=_choice(ctx, value, "dataset", "photos", DatasetConfig.photos, get_args(PhotoPlacement)),
        yolo=_flag(ctx, value, "dataset", "yolo", DatasetConfig.yolo),
        keep_empty_categories=_flag(ctx, value, "dataset", "keep_empty_categories",
                                    DatasetConfig.keep_empty_categories),
    )


def _flag(ctx: _Context, table: dict, section: str, key: str, default: bool) -> bool:
    value = table.get(key, default)
    if not isinstance(value, bool):
        raise ctx.error(f"{section}.{key}", f"{value!r} is not true or false")
    return value


def _model(ctx: _Context, value: Any) -> ModelConfig:
    ctx.check_keys(value, "model", MODEL_KEYS)
    max_mb = _int(ctx, value, "model", "ifczip_max_mb", ModelConfig.ifczip_max_bytes // MIB, minimum=1)
    max_ratio = _int(ctx, value, "model", "ifczip_max_ratio", int(ModelConfig.ifczip_max_ratio), minimum=1)
    return ModelConfig(ifczip_max_bytes=max_mb * MIB, ifczip_max_ratio=float(max_ratio))


def _cache(ctx: _Context, value: Any) -> CacheSettings:
    ctx.check_keys(value, "cache", CACHE_KEYS)
    folder = value.get("folder")
    if folder is not None and (not isinstance(folder, str) or is_url(folder)):
        raise ctx.error("cache.folder", f"expected a local folder, got {folder!r} (the cache is never remote)")
    limit = value.get("size_limit_gb", CacheSettings.size_limit_gb)
    if not _is_number(limit) or not math.isfinite(limit) or limit <= 0:
        raise ctx.error("cache.size_limit_gb", f"expected a positive number of GB, got {limit!r}")
    return CacheSettings(folder=None if folder is None else ctx.location(folder, "cache.folder"),
                         size_limit_gb=float(limit))


def _labels(ctx: _Context, value: Any) -> LabelSettings:
    ctx.check_keys(value, "labels", ("min_visible_px", "min_visib_fract", "segmentation_format", "crops", "occlusion"))
    return LabelSettings(
        min_visible_px=_int(ctx, value, "labels", "min_visible_px", LabelSettings.min_visible_px, minimum=0),
        min_visib_fract=_fraction(ctx, value, "labels", "min_visib_fract", LabelSettings.min_visib_fract),
        segmentation_format=_choice(ctx, value, "labels", "segmentation_format",
                                    LabelSettings.segmentation_format, get_args(SegmentationFormat)),
        crops=_flag(ctx, value, "labels", "crops", LabelSettings.crops),
        occlusion=_choice(ctx, value, "labels", "occlusion", LabelSettings.occlusion, get_args(Occlusion)),
    )


def _split(ctx: _Context, value: Any) -> SplitSettings:
    ctx.check_keys(value, "split", ("ratios", "split_by", "seed"))
    ratios = value.get("ratios", list(SplitSettings.ratios))
    if (not isinstance(ratios, list) or len(ratios) != 3
            or not all(_is_number(r) and 0.0 <= r <= 1.0 for r in ratios)
            or not math.isclose(sum(ratios), 1.0, abs_tol=1e-6)):
        raise ctx.error("split.ratios", f"expected [train, val, test] in [0, 1] summing to 1, got {ratios!r}")
    return SplitSettings(
        ratios=(float(ratios[0]), float(ratios[1]), float(ratios[2])),
        split_by=_choice(ctx, value, "split", "split_by", SplitSettings.split_by, get_args(SplitBy)),
        seed=_int(ctx, value, "split", "seed", SplitSettings.seed, minimum=0),
    )


def _render(ctx: _Context, value: Any) -> RenderSettings:
    ctx.check_keys(value, "render", ("backend", "batch_size", "prefer", "tie_tolerance_m"))
    prefer = value.get("prefer", [])
    if not isinstance(prefer, list) or not all(isinstance(p, str) for p in prefer):
        raise ctx.error("render.prefer", f"{prefer!r} is not a list of IFC file names")
    tie = value.get("tie_tolerance_m", RenderSettings.tie_tolerance_m)
    if not _is_number(tie) or not 0 <= tie <= 1:
        raise ctx.error("render.tie_tolerance_m", f"{tie!r} is not a distance in metres between 0 and 1")
    return RenderSettings(
        backend=_choice(ctx, value, "render", "backend", RenderSettings.backend, RENDER_BACKENDS),
        batch_size=_int(ctx, value, "render", "batch_size", RenderSettings.batch_size, minimum=1),
        prefer=tuple(prefer), tie_tolerance_m=float(tie),
    )


def _int(ctx: _Context, table: Mapping[str, Any], prefix: str, name: str, default: int, minimum: int) -> int:
    value = table.get(name, default)
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ctx.error(f"{prefix}.{name}", f"expected an integer >= {minimum}, got {value!r}")
    return value


def _fraction(ctx: _Context, table: Mapping[str, Any], prefix: str, name: str, default: float) -> float:
    value = table.get(name, default)
    if not _is_number(value) or not 0.0 <= value <= 1.0:
        raise ctx.error(f"{prefix}.{name}", f"expected a number in [0, 1], got {value!r}")
    return float(value)


def _choice(ctx: _Context, table: Mapping[str, Any], prefix: str, name: str, default: str,
            choices: Sequence[str]) -> Any:
    value = table.get(name, default)
    if value not in choices:
        raise ctx.error(f"{prefix}.{name}", f"{value!r} is not one of {', '.join(choices)}")
    return value
