"""A grasp experience: what the robot keeps of one successful (or annotated) grasp.

docs/design.md section 3's contract. One :class:`Experience` is one database row; a stored grasp is a
*group* of rows: the view as seen (``rotation_deg == 0``) and its in-plane-rotated duplicates
(-90, -45, +45, +90 degrees), each with its own descriptor, crop, VD-NOC, ROI and grasp.

Frames: a row's camera frame is the crop's camera (OpenCV, metres). A duplicate lives in a
*virtual* camera, the real one rolled by ``rotation_deg`` about the ray through the crop centre
(which passes through the object's 3D mask centroid); its ``T_cam_grasp`` is the grasp in that
virtual frame. Rolling a camera about its centre keeps every ray, so a duplicate shows exactly
the surface the real view saw, only re-imaged.

A *mirrored* group (``build_group(..., mirror=True)``) is the view reflected in the plane through
the camera centre that holds the crop's centre ray and the camera's y axis (the image flipped
left to right about the crop's centre), with its rolls: for an object with a plane of mirror
symmetry (a mug through its handle, a box, a bottle) it is a view of the same object at another
pose, a mug's handle on the other side.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class Experience:
    """One row of the experience database (S = the model's crop size, D = its descriptor size).

    Attributes:
        descriptor: (D,) float32 f_e of the geometry encoder.
        normals: (S, S, 3) float32 normals crop (the encoder's input), 0 off the object.
        vdnoc: (S, S, 3) float32 VD-NOC of the crop (z flipped), 0 off the object.
        mask: (S, S) bool object pixels of the crop.
        depth_crop: (S, S) float32 metres of the object pixels (0 elsewhere).
        roi: (S, S) bool object pixels inside the gripper's closing region at the grasp.
        K_crop: (3, 3) float64 intrinsics of the crop.
        vdnoc_center, vdnoc_extent: (3,) float64 eq. 1 normalisation of this view (metres).
        T_cam_grasp: (4, 4) float64 gripper pose in this row's camera frame.
        width: grasp opening in metres.
        rotation_deg: in-plane roll of this row (0 for the view as seen).
        code: (D,) float32 c_e of the VD-NOC encoder, or None (then recomputed from ``vdnoc``).
        skips: the VD-NOC encoder's skip features the decoder uses (half their channels), fine to
            coarse, float32 (S/2, S/2, C1) ... (S/32, S/32, C5); None when ``code`` is None.
        depth, image_mask, K: the full image (H, W) float32 metres, (H, W) bool and its (3, 3)
            intrinsics, kept on the row with ``rotation_deg == 0`` only (None elsewhere).
        object_id, class_name: labels when known (None otherwise).
        source: where it came from ("annotation", "trial:<id>", ...).
        group: id of the group's first row (set by the database), None before it is stored.
        id: the row's id in the database, None before it is stored.
    """

    descriptor: np.ndarray
    normals: np.ndarray
    vdnoc: np.ndarray
    mask: np.ndarray
    depth_crop: np.ndarray
    roi: np.ndarray
    K_crop: np.ndarray
    vdnoc_center: np.ndarray
    vdnoc_extent: np.ndarray
    T_cam_grasp: np.ndarray
    width: float
    rotation_deg: float = 0.0
    code: np.ndarray | None = None
    skips: tuple[np.ndarray, ...] | None = None
    depth: np.ndarray | None = None
    image_mask: np.ndarray | None = None
    K: np.ndarray | None = None
    object_id: str | None = None
    class_name: str | None = None
    source: str = "annotation"
    outcome: str = "succeeded"  # "failed": a grasp that did not hold (docs/design.md, failures)
    group: int | None = None
    id: int | None = None


# ---------------------------------------------------------------------------------------------
# Building experiences
# ---------------------------------------------------------------------------------------------
ROTATIONS_DEG = (0.0, -90.0, -45.0, 45.0, 90.0)  # the paper's in-plane duplicates


def roll_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_rad`` about the unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    cross = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * cross + (1 - np.cos(angle_rad)) * cross @ cross


def mirror_across(axis: np.ndarray) -> np.ndarray:
    """(3, 3) reflection in the plane through the camera centre holding ``axis`` (a ray, camera
    frame) and the camera's y axis: for a ray near the optical axis, x -> -x."""
    normal = np.cross(np.asarray(axis, dtype=np.float64), [0.0, 1.0, 0.0])
    normal /= np.linalg.norm(normal)
    return np.eye(3) - 2.0 * np.outer(normal, normal)


def reimaged_depth(
    depth: np.ndarray, mask: np.ndarray, K_crop: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The crop a camera sees after its scene is rotated (or reflected) by ``R`` about the camera
    centre.

    Each new pixel looks up (nearest) the old pixel whose ray ``R^T`` maps its own ray onto,
    and takes that point moved by ``R``; its depth is the moved point's z.

    Args:
        depth: (S, S) float32 metres, 0 off the object. mask: (S, S) bool.
        K_crop: (3, 3) intrinsics of the crop. R: (3, 3) orthogonal, in the camera frame.

    Returns:
        (S, S) float32 depth and (S, S) bool mask of the re-imaged view.
    """
    from render.camera import pixel_rays

    S = depth.shape[0]
    rays = pixel_rays(K_crop, S, S) @ R  # rows: R^T r
    uvw = rays @ K_crop.T
    valid = uvw[..., 2] > 0
    u = np.floor(uvw[..., 0] / np.where(valid, uvw[..., 2], 1)).astype(np.int64)
    v = np.floor(uvw[..., 1] / np.where(valid, uvw[..., 2], 1)).astype(np.int64)
    valid &= (u >= 0) & (u < S) & (v >= 0) & (v < S)
    u, v = np.where(valid, u, 0), np.where(valid, v, 0)
    source = pixel_rays(K_crop, S, S)[v, u] * depth[v, u][..., None]
    new_mask = valid & mask[v, u]
    z = (source @ R.T)[..., 2]
    return np.where(new_mask, z, 0).astype(np.float32), new_mask


def group_from_image(
    model,
    depth: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    T_cam_grasp: np.ndarray,
    width: float,
    *,
    keep_image: bool = True,
    **labels,
) -> list[Experience]:
    """:func:`build_group` of a full depth image (H, W) and object mask: the view is
    preprocessed (``render.preprocess.preprocess`` at the model's crop size) as every input is.
    ``keep_image`` stores the full depth and mask on the first row; ``labels`` are
    ``object_id``, ``class_name``, ``source``, ``rotations_deg``, ``cache_decoder``, ``mirror``."""
    from render.preprocess import preprocess

    crop = preprocess(depth, mask, K, size=model.config.crop_size)
    image = {"depth": depth, "image_mask": mask} if keep_image else {}
    return build_group(model, crop, T_cam_grasp, width, **image, **labels)


def build_group(
    model,
    crop,
    T_cam_grasp: np.ndarray,
    width: float,
    *,
    depth: np.ndarray | None = None,
    image_mask: np.ndarray | None = None,
    object_id: str | None = None,
    class_name: str | None = None,
    source: str = "annotation",
    rotations_deg: tuple[float, ...] = ROTATIONS_DEG,
    cache_decoder: bool = True,
    mirror: bool = False,
) -> list[Experience]:
    """One stored grasp as database rows: the view and its in-plane-rotated duplicates.

    Args:
        model: an inference model (``dgcmjax.network.loading.load_model``) of crop size S.
        crop: the view's preprocessed crop (``render.preprocess.preprocess(..., size=S)``).
        T_cam_grasp: (4, 4) grasp pose in the camera frame; width: its opening (metres).
        depth, image_mask: the full image, kept on the first row.
        rotations_deg: the rolls; the first must be 0 (the view as seen).
        cache_decoder: store the VD-NOC encoder's code and skips (faster retrieval, more disk).
        mirror: the rows of the view mirrored (:func:`mirror_across` its centre ray) instead, the
            grasp reflected with it and its closing axis turned (a reflection of a parallel-jaw
            gripper is the gripper again); the full image is not kept (it shows the unmirrored view).

    Each duplicate is the view rolled about the ray through the crop centre (the mask's 3D
    centroid, so the crop stays centred): its crop re-imaged by :func:`reimaged_depth`, normals and
    VD-NOC recomputed from that depth by the preprocessing everything else uses, the grasp rolled
    with it, the ROI measured again.
    """
    from dgcmjax.experience.transfer import roi_mask
    from render.preprocess import finish_crop

    if rotations_deg[0] != 0:
        raise ValueError("the first rotation must be 0 (the view as seen)")
    S = crop.mask.shape[0]
    axis = np.linalg.solve(crop.K_crop, np.array([S / 2, S / 2, 1.0]))
    reflection = mirror_across(axis) if mirror else np.eye(3)
    if mirror:
        depth = image_mask = None
    crops, grasps = [], []
    for angle in rotations_deg:
        R = roll_about(axis, np.deg2rad(angle)) @ reflection
        if angle == 0 and not mirror:
            view = crop
        else:
            moved, moved_mask = reimaged_depth(crop.depth, crop.mask, crop.K_crop, R)
            view = finish_crop(crop.window, crop.K, moved, moved_mask)
        T = T_cam_grasp.copy()
        T[:3, :] = R @ T_cam_grasp[:3, :]
        if mirror:
            T[:3, 0] *= -1.0  # det(R) = -1: turning the closing axis makes the frame right-handed
        crops.append(view)
        grasps.append(T)
    normals = np.stack([c.normals for c in crops]).astype(np.float32)
    vdnoc = np.stack([c.vdnoc for c in crops]).astype(np.float32)
    descriptors = model.encode(normals)
    codes, skips = model.encode_vdnoc(vdnoc) if cache_decoder else (None, None)
    rows = []
    for k, (view, T) in enumerate(zip(crops, grasps, strict=True)):
        rows.append(
            Experience(
                descriptor=descriptors[k],
                normals=normals[k],
                vdnoc=vdnoc[k],
                mask=view.mask,
                depth_crop=view.depth,
                roi=roi_mask(view.points, view.mask, T, width),
                K_crop=view.K_crop,
                vdnoc_center=view.vdnoc_center,
                vdnoc_extent=view.vdnoc_extent,
                T_cam_grasp=T,
                width=float(width),
                rotation_deg=float(rotations_deg[k]),
                code=None if codes is None else codes[k],
                skips=None if skips is None else tuple(s[k] for s in skips),
                depth=depth if k == 0 else None,
                image_mask=image_mask if k == 0 else None,
                K=crop.K if k == 0 and depth is not None else None,
                object_id=object_id,
                class_name=class_name,
                source=source,
            )
        )
    return rows
