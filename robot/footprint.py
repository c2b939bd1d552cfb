"""The object's bottom in its mask: contact-band pixels under the object's cluster.

Segmentation (``robot/segmentation.py``) leaves out every point lower than ``min_height`` (6 mm)
above the table: the contact band, where table and object cannot be told apart by height alone
through the sensor's noise. With ``keep_bottom`` the cluster is continued down to the table; a
band pixel (height below ``min_height``) joins the mask when all three hold:

1. **Curtain**: every cluster point lower than ``min_height + reach`` (10 mm) is extended straight
   down (along the plane's normal) to the plane; the pixel lies on one such segment's image. The
   object's wall seen above the band continues down those pixels; the table in front of the
   wall's foot lies beyond them, and the table under an overhang (a mug's handle, a bowl's rim,
   the sides of a lying can, whose lowest visible points stand more than a centimetre above the
   table) under no low point.
2. **Clearance**: it stands ``sigmas`` (2) robust standard deviations of the band's heights (the
   table's own noise: 1.4 mm through the head camera's sensor model) above the plane, and at
   least ``floor`` (0.5 mm: ideal depth). The table under a foot that draws in below the band
   (the 2-4 mm chamfered feet of cans, bottles and mugs) lies under the curtain too, as low as
   the table anywhere.
3. **Image**: it is 8-connected to the cluster's pixels through such band pixels.

Pixels without a return (the projector's shadow, dropouts) are never added: they hold no point.
What still comes back wrongly: table pixels under the curtain that the noise lifts above the
clearance. What stays lost: the bottom below the clearance (through the sensor about 3 mm).

Frames and units: OpenCV camera frame, metres, pixels (centres at +0.5); a plane is
``(a, b, c, d)`` with a unit normal towards the camera (``robot.plane``).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import label

from robot.plane import height_above

FOOT_REACH_M = 0.004  # the curtain hangs from cluster points this far above the band at most
CLEARANCE_SIGMAS = 2.0  # a band point stands this many table-height deviations above the plane
MIN_CLEARANCE_M = 0.0005  # ... and at least this high (ideal depth: the plane fit's error)
CURTAIN_SAMPLES = 9  # points a curtain segment is sampled at (about a pixel apart)


def curtain(
    points: np.ndarray, K: np.ndarray, plane: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """(H, W) bool pixels of the vertical segments from (M, 3) camera-frame ``points`` (metres)
    down to ``plane`` (4,), projected through ``K`` (3, 3) into an image of ``shape``."""
    t = np.linspace(0.0, 1.0, CURTAIN_SAMPLES)
    drop = height_above(points, plane)[:, None, None] * plane[:3]  # (M, 1, 3)
    samples = (points[:, None, :] - t[None, :, None] * drop).reshape(-1, 3)
    samples = samples[samples[:, 2] > 0]
    uv = np.floor((samples @ K.T)[:, :2] / samples[:, 2:3]).astype(np.int64)
    inside = (uv >= 0).all(axis=1) & (uv[:, 0] < shape[1]) & (uv[:, 1] < shape[0])
    image = np.zeros(shape, dtype=bool)
    image[uv[inside, 1], uv[inside, 0]] = True
    return image


def bottom_points(
    points: np.ndarray,
    valid: np.ndarray,
    K: np.ndarray,
    plane: np.ndarray,
    chosen: np.ndarray,
    min_height: float,
    reach: float = FOOT_REACH_M,
    sigmas: float = CLEARANCE_SIGMAS,
    floor: float = MIN_CLEARANCE_M,
) -> np.ndarray:
    """The contact-band points that belong to the object (module docstring).

    Args:
        points: (N, 3) camera-frame points of the ``valid`` pixels, row-major, metres.
        valid: (H, W) bool pixels with a point. K: (3, 3) their intrinsics, pixels.
        plane: (4,) table plane, unit normal towards the camera.
        chosen: (N,) bool the object's cluster among ``points``.
        min_height: the contact band's top, metres (segmentation's ``min_height``).
        reach: the curtain hangs from cluster points lower than ``min_height + reach``, metres.
        sigmas, floor: band points lower than ``sigmas`` robust deviations of the band's
            heights (the table's noise) above the plane, or than ``floor`` metres, stay out.

    Returns:
        (N,) bool band points to add to ``chosen`` (none of them in it).
    """
    height = height_above(points, plane)
    low = chosen & (height < min_height + reach)
    band = (np.abs(height) < min_height) & ~chosen
    if not low.any() or not band.any():
        return np.zeros(len(points), dtype=bool)
    table = height[band]
    spread = 1.4826 * np.median(np.abs(table - np.median(table)))  # robust standard deviation
    band &= height >= max(sigmas * spread, floor)
    band &= curtain(points[low], K, plane, valid.shape)[valid]
    image = np.zeros(valid.shape, dtype=bool)
    image[valid] = band | chosen
    components, _ = label(image, structure=np.ones((3, 3), dtype=bool))
    touching = np.unique(components[valid][chosen])
    return band & np.isin(components[valid], touching[touching > 0])
