"""Photos worked on at a reduced size (the occlusion methods): the JPEG reduction factor that brings a
photo under a size, the full-size pixels a reduced pixel stands for, and a reduced mask scaled back."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def reduction(width: int, height: int, work_px: int) -> int:
    """The reduced-decode factor (1, 2, 4 or 8, as JPEG decodes) that brings the long side to at most
    work_px (or as near as 8 gets)."""
    factor = 1
    while max(width, height) / factor > work_px and factor < 8:
        factor *= 2
    return factor


def check_reduced(small_shape: tuple[int, ...], width: int, height: int, factor: int) -> None:
    """ValueError unless small_shape (h, w, ...) is the full size divided by factor, rounded up (JPEG)
    or down (PNG)."""
    small_h, small_w = small_shape[:2]
    if abs(small_w - width / factor) >= 1 or abs(small_h - height / factor) >= 1:
        raise ValueError(f"the reduced photo is {small_w} x {small_h} px, not 1/{factor} of {width} x {height} px")


def sampled_pixels(size_px: int, small_px: int, factor: int) -> np.ndarray:
    """The full-size pixel index that stands for each reduced pixel (the one at its centre)."""
    return np.minimum(np.arange(small_px) * factor + factor // 2, size_px - 1)


def to_full_size(mask: npt.NDArray[np.bool_], width: int, height: int, factor: int) -> npt.NDArray[np.bool_]:
    """(height, width) bool: reduced pixel (i, j) covers the full-size pixels (i f .. i f + f - 1, j f ..)."""
    import cv2

    small_h, small_w = mask.shape
    if factor == 1 and mask.shape == (height, width):
        return mask.copy()
    padded = np.zeros((-(-height // factor), -(-width // factor)), np.uint8)
    rows, cols = min(small_h, padded.shape[0]), min(small_w, padded.shape[1])
    padded[:rows, :cols] = mask[:rows, :cols]
    if rows < padded.shape[0]:  # a PNG rounded down: the last full-size rows take the last reduced row
        padded[rows:, :cols] = mask[rows - 1, :cols]
    if cols < padded.shape[1]:
        padded[:, cols:] = padded[:, cols - 1:cols]
    full = cv2.resize(padded, (padded.shape[1] * factor, padded.shape[0] * factor), interpolation=cv2.INTER_NEAREST)
    return full[:height, :width].astype(bool)
