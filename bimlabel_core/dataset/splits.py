"""Train/val/test splits, seeded, by image or by observation date; and the photos that get overlays.

Units are ordered by a hash of the seed and their key, so a split does not depend on the input order,
and adding photos to a site moves few of those already placed.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from bimlabel_core.config.site import SPLITS, SplitBy, SplitSettings

OVERLAYS_PER_OBSERVATION = 8
"""How many photos of an observation get an overlay JPEG (dataset/overlays/<date>/)."""


def assign_splits(image_keys: Sequence[str], groups: Sequence[str] | None = None,
                  ratios: tuple[float, float, float] = SplitSettings.ratios, seed: int = SplitSettings.seed,
                  split_by: SplitBy = SplitSettings.split_by) -> dict[str, str]:
    """key -> "train" | "val" | "test", seeded and independent of the input order (keys sorted).

    split_by="image" splits images one by one (groups are ignored); "observation" keeps each group
    (e.g. the observation date of each image) in one split, and ratios count groups. Units are ordered
    by a hash of (seed, unit), so adding images moves few others. Counts follow the ratios by largest
    remainder; then, when there are at least as many units as splits with a positive ratio, each of
    those gets one (3 images -> 1/1/1), and train always gets one when its ratio is positive.
    """
    keys = [str(k) for k in image_keys]
    splits = split_indices(keys, groups, ratios, seed, split_by)
    return dict(sorted(zip(keys, (SPLITS[i] for i in splits.tolist()), strict=True)))


def split_indices(image_keys: Sequence[str], groups: Sequence[str] | None = None,
                  ratios: tuple[float, float, float] = SplitSettings.ratios, seed: int = SplitSettings.seed,
                  split_by: SplitBy = SplitSettings.split_by) -> npt.NDArray[np.uint8]:
    """assign_splits as one byte per image, in the keys' order: 0 train, 1 val, 2 test (SPLITS). For
    many images: about 50 bytes an image while it works, where the dict takes a few hundred."""
    ratios_f = tuple(float(r) for r in ratios)
    if len(ratios_f) != 3 or min(ratios_f) < 0 or sum(ratios_f) <= 0:
        raise ValueError(f"ratios must be three numbers >= 0 with a positive sum, got {ratios}")
    if split_by == "image":
        units: Sequence[str] = image_keys
        unit_of_image = None
    elif split_by == "observation":
        if groups is None or len(groups) != len(image_keys):
            raise ValueError("split_by='observation' needs one group per image key")
        if len({str(k) for k in image_keys}) != len(image_keys):
            raise ValueError("image keys must be unique")
        units = sorted({str(g) for g in groups})
        position = {u: i for i, u in enumerate(units)}
        unit_of_image = np.fromiter((position[str(g)] for g in groups), np.int64, len(groups))
    else:
        raise ValueError(f"split_by must be 'image' or 'observation', got {split_by!r}")
    order = _hash_order(units, seed)
    split_of_unit = np.empty(len(units), np.uint8)
    split_of_unit[order] = np.repeat(np.arange(3, dtype=np.uint8), split_counts(len(units), ratios_f))
    return split_of_unit if unit_of_image is None else split_of_unit[unit_of_image]


def _hash_order(units: Sequence[str], seed: int) -> npt.NDArray[np.intp]:
    """Positions of the units sorted by _hash(seed, unit) (ValueError when two are equal)."""
    n = len(units)
    digests = bytearray(32 * n)
    for i, unit in enumerate(units):
        digests[32 * i:32 * i + 32] = _hash(seed, str(unit))
    # four big-endian 64-bit words per digest, compared word by word: the digests' byte order
    words = np.frombuffer(digests, ">u8").reshape(n, 4).astype(np.uint64)
    del digests
    order = np.lexsort((words[:, 3], words[:, 2], words[:, 1], words[:, 0]))
    first = words[order, 0]
    for k in np.flatnonzero(first[1:] == first[:-1]).tolist():
        if str(units[order[k]]) == str(units[order[k + 1]]):
            raise ValueError(f"image keys must be unique, repeated: {str(units[order[k]])!r}")
    return order


def split_counts(n: int, ratios: tuple[float, float, float]) -> tuple[int, int, int]:
    """How many of n units go to train, val and test (see assign_splits)."""
    if n <= 0:
        return 0, 0, 0
    total = sum(ratios)
    ideal = [n * r / total for r in ratios]
    counts = [int(np.floor(v)) for v in ideal]
    by_remainder = sorted(range(3), key=lambda i: (-(ideal[i] - counts[i]), i))
    for i in by_remainder[: n - sum(counts)]:
        counts[i] += 1
    positive = [i for i in range(3) if ratios[i] > 0]
    wanted = positive if n >= len(positive) else positive[:1]  # train first
    for i in wanted:
        if counts[i] == 0:
            donor = max(range(3), key=lambda j: (counts[j], -j))
            counts[donor] -= 1
            counts[i] += 1
    return counts[0], counts[1], counts[2]


def overlay_sample(image_names: Sequence[str], n: int = OVERLAYS_PER_OBSERVATION) -> set[str]:
    """The photos of an observation that get an overlay: n of them evenly spread over `image_names` (in
    the order given, the camera table's), every (len // n)-th from the first; all when there are at
    most n."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    step = max(1, len(image_names) // n)
    return set(image_names[::step][:n])


def _hash(seed: int, unit: str) -> bytes:
    """SHA-256 of (seed, unit): the bytes sort as their hex digest does, in half the memory."""
    return hashlib.sha256(f"{int(seed)}\0{unit}".encode()).digest()


