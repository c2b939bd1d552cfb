"""The paper's input preprocessing: object crop, surface normals and VD-NOC (eq. 1).

One code path serves data generation (which renders the crop window directly) and inference on
real depth images (which resamples the window out of the full image): both end in
:func:`finish_crop`, so a network sees the same kind of input in training and on the robot.

Frames and units: camera frame (OpenCV), metres; images HWC.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np

from render import kernels
from render.camera import CropWindow, crop_window, resample_nearest

CROP_EXTENT_M = 0.3  # side of the crop at the mask centroid's depth (paper)
CROP_SIZE = 128  # crop side in pixels (paper)
NORMAL_SIGMA_PX = 2.0  # Gaussian smoothing of depth before normals (NOL get_normal)
MIN_MASK_PIXELS = 20  # fewer object pixels than this is not an object view
# Plausible depth of an object for a depth camera (metres): a view whose object pixels have their
# median outside this range is in the wrong units (e.g. float millimetres read as metres).
MIN_OBJECT_DEPTH_M = 0.1
MAX_OBJECT_DEPTH_M = 10.0


class PreprocessError(ValueError):
    """Input that cannot become a network input; the message names the problem and the fix."""


class Crop:
    """A preprocessed object crop (S = window.size).

    Attributes:
        window: where the crop lies in the full image.
        K: (3, 3) full-image intrinsics.
        K_crop: (3, 3) intrinsics of the S x S crop.
        depth: (S, S) float32 metres, 0 outside the object or where there is no return.
        mask: (S, S) bool object pixels with valid depth.
        normals: (S, S, 3) float32 unit surface normals in the camera frame, facing the camera,
            0 outside ``mask``.
        vdnoc_center, vdnoc_extent: (3,) float64 normalisation of eq. 1 over the mask's points.
        points: (S, S, 3) float64 camera-frame points of the pixels (metres), 0 outside ``mask``
            (computed on first use).
        vdnoc: (S, S, 3) float32 VD-NOC of the crop, z flipped, 0 outside ``mask`` (computed on
            first use; data generation stores depth, not these).
    """

    def __init__(
        self,
        window: CropWindow,
        K: np.ndarray,
        depth: np.ndarray,
        mask: np.ndarray,
        normals: np.ndarray,
        vdnoc_center: np.ndarray,
        vdnoc_extent: np.ndarray,
    ) -> None:
        self.window = window
        self.K = K
        self.K_crop = window.K_crop(K)
        self.depth = depth
        self.mask = mask
        self.normals = normals
        self.vdnoc_center = vdnoc_center
        self.vdnoc_extent = vdnoc_extent

    @cached_property
    def _points_and_vdnoc(self) -> tuple[np.ndarray, np.ndarray]:
        points, vdnoc, _, _ = kernels.points_and_vdnoc(
            self.depth, self.mask, *intrinsic_params(self.K_crop)
        )
        return points, vdnoc

    @property
    def points(self) -> np.ndarray:
        return self._points_and_vdnoc[0]

    @property
    def vdnoc(self) -> np.ndarray:
        return self._points_and_vdnoc[1]


# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------
def surface_normals(
    depth: np.ndarray, mask: np.ndarray, K: np.ndarray, sigma_px: float = NORMAL_SIGMA_PX
) -> np.ndarray:
    """Unit surface normals of the masked object from its depth, as NOL's ``get_normal``.

    The depth of the mask is smoothed with a Gaussian of ``sigma_px`` (truncated at 2 sigma) by
    normalised convolution (``G * (z m) / G * m``): holes inside the object are filled from their
    surroundings and the object is never blurred into the background or the table (NOL inpaints,
    then blurs; on valid pixels this is the same without an inpainting pass). Tangents follow
    from the intrinsics: with ``P(u, v) = z(u, v) * ray(u, v)``,
    ``n ~ dP/dv x dP/du = (fx z_u, fy z_v, -(z + fx x z_u + fy y z_v))`` where ``(x, y, 1)`` is
    the pixel's ray and ``z_u, z_v`` are central differences.

    Args:
        depth: (H, W) metres, 0 = no return.
        mask: (H, W) bool object pixels (only pixels with depth > 0 are used).
        K: (3, 3) intrinsics of this image.
        sigma_px: smoothing in pixels.

    Returns:
        (H, W, 3) float32 camera-frame unit normals facing the camera (n_z < 0), 0 outside mask.
    """
    return kernels.surface_normals(
        np.ascontiguousarray(depth, dtype=np.float32),
        np.ascontiguousarray(mask, dtype=bool),
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        float(sigma_px),
        normal_radius_px(sigma_px),
    )


def normal_radius_px(sigma_px: float) -> int:
    """Radius in pixels of the normals' Gaussian of ``sigma_px`` pixels (truncated at 2 sigma)."""
    return int(np.ceil(2 * sigma_px))


def vdnoc_normalisation(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 1's per-axis centre ``(max + min) / 2`` and extent ``max |p - centre|`` of (N, 3) points.

    A degenerate axis (all points equal) gets extent 1e-6 so the division stays finite.
    """
    # Column by column: reducing a C-ordered (N, 3) array along axis 0 is ~30x slower.
    lo = np.array([points[:, i].min() for i in range(3)])
    hi = np.array([points[:, i].max() for i in range(3)])
    center = (hi + lo) / 2
    extent = np.maximum((hi - lo) / 2, 1e-6)
    return center, extent


def to_vdnoc(points: np.ndarray, center: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """VD-NOC of camera-frame points (..., 3): ``(p - centre) / extent`` per axis, z flipped."""
    v = (points - center) / extent
    v[..., 2] *= -1.0
    return v


def from_vdnoc(vdnoc: np.ndarray, center: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) in metres of VD-NOC values (inverse of :func:`to_vdnoc`)."""
    v = np.array(vdnoc, dtype=np.float64, copy=True)
    v[..., 2] *= -1.0
    return v * extent + center


def intrinsic_params(K: np.ndarray) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` of a (3, 3) pinhole matrix, as Python floats (kernel arguments)."""
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def mask_centroid(depth: np.ndarray, mask: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(3,) mean camera-frame point of the mask's pixels with valid depth (metres)."""
    mean, _, _ = kernels.masked_mean_point(
        np.ascontiguousarray(depth, dtype=np.float32),
        np.ascontiguousarray(mask, dtype=bool),
        *intrinsic_params(K),
    )
    return mean


# ---------------------------------------------------------------------------------------------
# The one preprocessing path
# ---------------------------------------------------------------------------------------------
def finish_crop(
    window: CropWindow, K: np.ndarray, depth_crop: np.ndarray, mask_crop: np.ndarray
) -> Crop:
    """Turn a depth crop (S, S) and object mask (S, S) into the network input and VD-NOC.

    Shared by data generation (depth rendered through ``window.K_crop(K)``) and inference
    (depth resampled out of a real image by :func:`preprocess`).
    """
    K_crop = window.K_crop(K)
    mask = np.asarray(mask_crop, dtype=bool) & (depth_crop > 0)
    depth_crop = np.where(mask, depth_crop, 0).astype(np.float32)
    require_mask_pixels(int(np.count_nonzero(mask)))
    normals = surface_normals(depth_crop, mask, K_crop)
    center, extent = kernels.vdnoc_normalisation(depth_crop, mask, *intrinsic_params(K_crop))
    return Crop(window, np.asarray(K, dtype=np.float64), depth_crop, mask, normals, center, extent)


def require_mask_pixels(count: int) -> None:
    """PreprocessError unless a crop's object mask has ``count >= MIN_MASK_PIXELS`` pixels."""
    if count < MIN_MASK_PIXELS:
        raise PreprocessError(
            f"only {count} object pixels with valid depth in the crop (need at least "
            f"{MIN_MASK_PIXELS}): the mask is empty, tiny, or lies on missing depth"
        )


def depth_dtype_problem(dtype: np.dtype) -> str | None:
    """Why an array of ``dtype`` is not a depth image (None when it is one: real numbers, float
    metres or integer millimetres). Booleans (a mask passed as depth), complex numbers, strings,
    objects and dates are not depths."""
    dtype = np.dtype(dtype)
    if dtype.kind in "iuf":
        return None
    what = {"b": "booleans (is it a mask?)", "c": "complex numbers"}.get(dtype.kind, "")
    return (
        f"holds {what or dtype.name + ' values'} ({dtype.name}), not real-valued depth: pass "
        "float metres or integer (uint16) millimetres"
    )


def as_metres(depth: np.ndarray) -> np.ndarray:
    """Depth in metres (float32) from float metres or integer millimetres (uint16 sensors).

    Non-finite values become 0 (no return).

    Raises:
        PreprocessError: an array that is not real-valued (:func:`depth_dtype_problem`).
    """
    depth = np.asarray(depth)
    problem = depth_dtype_problem(depth.dtype)
    if problem is not None:
        raise PreprocessError(f"depth {problem}")
    if depth.dtype.kind in "iu":
        metres = depth.astype(np.float32) / np.float32(1000.0)
    else:
        metres = depth.astype(np.float32)
    return np.where(np.isfinite(metres), metres, np.float32(0.0))


def check_depth_range(metres: np.ndarray, valid: np.ndarray, integer: bool) -> None:
    """PreprocessError unless the median depth of the ``valid`` pixels (metres) is plausible.

    A depth camera sees an object between :data:`MIN_OBJECT_DEPTH_M` and
    :data:`MAX_OBJECT_DEPTH_M`; a median outside that is a unit error (float millimetres taken
    as metres puts the object kilometres away), and the message says which fix applies.

    Args:
        metres: (H, W) depth in metres (after :func:`as_metres`).
        valid: (H, W) bool object pixels with a return.
        integer: the input was integer (read as millimetres).
    """
    median = float(np.median(metres[valid]))
    if MIN_OBJECT_DEPTH_M <= median <= MAX_OBJECT_DEPTH_M:
        return
    lo, hi = MIN_OBJECT_DEPTH_M, MAX_OBJECT_DEPTH_M
    if integer:
        hint = (
            f"integer depth is read as millimetres ({median * 1000:.6g} mm on the object): pass "
            "uint16 millimetres, or float metres"
        )
    elif lo * 1000 <= median <= hi * 1000:
        hint = (
            "this float image looks like millimetres: pass metres (depth / 1000) or uint16 "
            "millimetres"
        )
    else:
        hint = "check its units: pass float metres or uint16 millimetres"
    raise PreprocessError(
        f"the object's depth (median {median:.6g} m over its {int(valid.sum())} pixels) lies "
        f"outside a depth camera's range, {lo}-{hi} m: {hint}"
    )


def check_intrinsics(K: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    """(3, 3) float64 pinhole matrix of ``K`` ((3, 3) or ``(fx, fy, cx, cy)``, pixels) for an
    image of ``shape`` (H, W).

    Raises:
        PreprocessError: K missing, not four or 3x3 finite numbers, fx or fy <= 0, or a
            principal point outside the image (0 <= cx <= W, 0 <= cy <= H): such a camera puts
            the object metres to the side of where it is seen.
    """
    if K is None:
        raise PreprocessError("camera intrinsics are missing: pass K (3x3) or (fx, fy, cx, cy)")
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise PreprocessError(
            f"intrinsics must be numbers, a 3x3 matrix or (fx, fy, cx, cy), got {K!r}"
        ) from None
    if K.shape == (4,):
        K = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise PreprocessError(
            f"intrinsics must be a 3x3 pinhole matrix or (fx, fy, cx, cy) with fx, fy > 0, got "
            f"{K.tolist()}"
        )
    h, w = shape[:2]
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (0 <= cx <= w and 0 <= cy <= h):
        raise PreprocessError(
            f"the principal point ({cx:g}, {cy:g}) px lies outside the {w} x {h} image: cx must "
            f"be within 0-{w} and cy within 0-{h} (pass this image's intrinsics, in pixels)"
        )
    return K


def check_distance(point: np.ndarray, what: str) -> None:
    """PreprocessError unless the camera-frame ``point`` (metres) lies within a depth camera's
    range of the camera (:data:`MAX_OBJECT_DEPTH_M`): with wrong intrinsics (a tiny focal
    length, say) an object seen at a plausible depth lands far to the side."""
    distance = float(np.linalg.norm(point))
    if not distance <= MAX_OBJECT_DEPTH_M:
        raise PreprocessError(
            f"{what} lies {distance:.4g} m from the camera, beyond a depth camera's "
            f"{MAX_OBJECT_DEPTH_M} m: check the intrinsics (fx, fy, cx, cy in pixels of this "
            "image) and the depth's units"
        )


def preprocess(
    depth: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    size: int = CROP_SIZE,
    extent_m: float = CROP_EXTENT_M,
) -> Crop:
    """Full depth image + object mask -> the network's crop (inference on real or rendered images).

    Args:
        depth: (H, W) depth, float metres or integer millimetres; 0 or NaN = no return.
        mask: (H, W) bool (or 0/1) object mask, same shape as ``depth``.
        K: (3, 3) intrinsics of the full image (or ``(fx, fy, cx, cy)``).
        size: crop side in pixels.
        extent_m: crop side in metres at the mask centroid's depth.

    Raises:
        PreprocessError: empty or tiny mask, no valid depth on the mask, shape mismatch, bad K
            (:func:`check_intrinsics`: a principal point outside the image too), depth that is
            not real-valued, object depths outside a camera's range (wrong units;
            :func:`check_depth_range`), an object farther than that range from the camera.
    """
    depth = np.asarray(depth)
    mask = np.asarray(mask)
    if depth.ndim != 2:
        raise PreprocessError(f"depth must be a single-channel (H, W) image, got {depth.shape}")
    K = check_intrinsics(K, depth.shape)
    if mask.shape != depth.shape:
        raise PreprocessError(
            f"mask shape {mask.shape} does not match depth shape {depth.shape}: "
            "pass the mask of this depth image (same resolution)"
        )
    metres = as_metres(depth)
    mask = mask.astype(bool)
    if not mask.any():
        raise PreprocessError("the object mask is empty: segment the object first")
    valid = mask & (metres > 0)
    if valid.sum() < MIN_MASK_PIXELS:
        raise PreprocessError(
            f"the mask has {int(valid.sum())} pixels with valid depth (need {MIN_MASK_PIXELS}): "
            "depth is all zero or NaN under the mask, or the mask is tiny"
        )
    check_depth_range(metres, valid, integer=depth.dtype.kind in "iu")
    centroid = mask_centroid(metres, valid, K)
    check_distance(centroid, "the object's centroid")
    window = crop_window(centroid, K, extent_m, size)
    return finish_crop(window, K, resample_nearest(metres, window), resample_nearest(valid, window))
