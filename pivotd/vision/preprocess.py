"""Pre-processing (thesis 7.1.2): grey conversion, Gaussian blur, Otsu threshold, opening."""

from __future__ import annotations

import cv2
import numpy as np

from pivotd.errors import VisionError


def to_grey(image: object) -> np.ndarray:
    """A 2-D uint8 view of ``image`` (grey, BGR or BGRA; uint8, uint16 or float in 0..1).

    Raises VisionError for anything that is not an image convertible to greyscale.
    """
    if not isinstance(image, np.ndarray):
        raise VisionError(f"not an image: expected a numpy array, got {type(image).__name__}")
    img = image
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3 and img.shape[2] in (3, 4):
        if img.dtype not in (np.uint8, np.uint16, np.float32):
            img = img.astype(np.float32)
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = cv2.cvtColor(img, code)
    if img.ndim != 2:
        raise VisionError(f"not greyscale-convertible: array of shape {image.shape}")
    if img.shape[0] < 32 or img.shape[1] < 32:
        raise VisionError(f"image too small: {img.shape[1]} x {img.shape[0]} px")
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return (img >> 8).astype(np.uint8)
    if img.dtype.kind == "f":
        if not np.all(np.isfinite(img)):
            raise VisionError("image contains non-finite values")
        top = 1.0 if float(img.max()) <= 1.0 else 255.0
        return np.clip(img * (255.0 / top) + 0.5, 0, 255).astype(np.uint8)
    if img.dtype.kind in "iub":
        return np.clip(img, 0, 255).astype(np.uint8)
    raise VisionError(f"not greyscale-convertible: dtype {img.dtype}")


def segment(grey: np.ndarray, blur_ksize: int, opening_ksize: int,
            threshold: float | None = None) -> np.ndarray:
    """Binary mask (uint8 0/255, dark objects = 255): Gaussian blur, Otsu (or the given
    ``threshold``, grey levels: dark is at or below it), opening."""
    blurred = cv2.GaussianBlur(grey, (blur_ksize, blur_ksize), 0) if blur_ksize > 1 else grey
    if threshold is None:
        _, mask = cv2.threshold(blurred, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    else:
        _, mask = cv2.threshold(blurred, float(threshold), 255, cv2.THRESH_BINARY_INV)
    if opening_ksize > 1:
        kernel = np.ones((opening_ksize, opening_ksize), np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    return mask


def otsu_threshold(grey: np.ndarray, blur_ksize: int) -> float:
    """The threshold (grey levels) Otsu's method picks for ``grey`` after the blur of
    :func:`segment`."""
    blurred = cv2.GaussianBlur(grey, (blur_ksize, blur_ksize), 0) if blur_ksize > 1 else grey
    t, _ = cv2.threshold(blurred, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    return float(t)
