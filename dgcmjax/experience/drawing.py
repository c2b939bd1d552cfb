"""Pictures of grasp proposals: crops as tiles, ROIs, a parallel gripper drawn in a view.

Tiles are (T, T, 3) uint8 RGB; normals and VD-NOC in [-1, 1] map to colours by ``(x + 1) / 2``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

FINGER_LENGTH = 0.05  # metres, drawn from the fingertips back to the palm
STEM_LENGTH = 0.05  # metres behind the palm


def colour_tile(image: np.ndarray, mask: np.ndarray, size: int) -> Image.Image:
    """(S, S, 3) values in [-1, 1] with mask (S, S) -> an RGB tile of ``size`` px (grey outside)."""
    rgb = np.where(mask[..., None], (np.clip(image, -1, 1) + 1) * 127.5, 40).astype(np.uint8)
    return Image.fromarray(rgb).resize((size, size), Image.NEAREST)


def highlight(tile: Image.Image, region: np.ndarray, colour=(255, 40, 40)) -> Image.Image:
    """The tile with ``region`` (S, S) bool blended towards ``colour``."""
    overlay = np.asarray(tile).astype(np.float32)
    up = np.asarray(Image.fromarray(region.astype(np.uint8) * 255).resize(tile.size, Image.NEAREST))
    sel = up > 0
    overlay[sel] = 0.45 * overlay[sel] + 0.55 * np.asarray(colour, np.float32)
    return Image.fromarray(overlay.astype(np.uint8))


def gripper_segments(T_cam_grasp: np.ndarray, width: float) -> list[np.ndarray]:
    """(2, 3) camera-frame line segments of a parallel gripper: two fingers, palm, stem."""
    h = width / 2
    local = [
        ((-h, 0, 0), (-h, 0, -FINGER_LENGTH)),
        ((h, 0, 0), (h, 0, -FINGER_LENGTH)),
        ((-h, 0, -FINGER_LENGTH), (h, 0, -FINGER_LENGTH)),
        ((0, 0, -FINGER_LENGTH), (0, 0, -FINGER_LENGTH - STEM_LENGTH)),
    ]
    R, t = T_cam_grasp[:3, :3], T_cam_grasp[:3, 3]
    return [np.asarray(seg, dtype=np.float64) @ R.T + t for seg in local]


def draw_gripper(
    tile: Image.Image,
    T_cam_grasp: np.ndarray,
    width: float,
    K: np.ndarray,
    image_size: int,
    colour=(255, 220, 0),
) -> Image.Image:
    """Draw the gripper on a tile showing an image of ``image_size`` px seen through ``K``."""
    scale = tile.size[0] / image_size
    out = tile.copy()
    draw = ImageDraw.Draw(out)
    for segment in gripper_segments(T_cam_grasp, width):
        if np.any(segment[:, 2] <= 0):
            continue
        uv = (segment @ K.T)[:, :2] / (segment @ K.T)[:, 2:3] * scale
        draw.line([tuple(uv[0]), tuple(uv[1])], fill=colour, width=3)
    return out


def labelled(tile: Image.Image, text: str) -> Image.Image:
    out = tile.copy()
    ImageDraw.Draw(out).text((4, 4), text, fill=(255, 255, 255))
    return out


def sheet(rows: Sequence[Sequence[Image.Image]], pad: int = 4) -> Image.Image:
    """Tiles in rows (each row left to right) on a dark background."""
    size = max(t.size[0] for row in rows for t in row)
    width = max(len(row) for row in rows) * (size + pad) + pad
    out = Image.new("RGB", (width, len(rows) * (size + pad) + pad), (20, 20, 20))
    for r, row in enumerate(rows):
        for c, tile in enumerate(row):
            out.paste(tile, (pad + c * (size + pad), pad + r * (size + pad)))
    return out


def proposal_sheet(result, tile: int = 192, neighbours: int = 4) -> Image.Image:
    """The PNG of ``python -m dgcmjax.commands.propose``.

    Row 1: the input's normals crop with the chosen grasp; its VD-NOC; then the nearest
    experiences' normals with their grasps (distance in the label). Row 2: the input with the ROI
    matched to each of those experiences (red), under the experience's own ROI.
    """
    crop = result.crop
    S = crop.mask.shape[0]
    best = result.best
    first = colour_tile(crop.normals, crop.mask, tile)
    if best is not None:
        first = draw_gripper(first, best.T_cam_grasp, best.width, crop.K_crop, S)
    top = [
        labelled(first, "input + chosen grasp" if best else "input: no grasp"),
        labelled(colour_tile(crop.vdnoc, crop.mask, tile), "input VD-NOC"),
    ]
    bottom = [labelled(colour_tile(crop.normals, crop.mask, tile), "ROI matched per experience")]
    by_experience = {p.experience_id: p for p in result.proposals}
    for e, d in list(zip(result.experiences, result.neighbour_distances, strict=True))[:neighbours]:
        t = highlight(colour_tile(e.normals, e.mask, tile), e.roi)
        t = draw_gripper(t, e.T_cam_grasp, e.width, e.K_crop, S)
        top.append(labelled(t, f"#{e.id} {e.class_name or ''} d={d:.2f}"))
        p = by_experience.get(e.id)
        t = colour_tile(crop.normals, crop.mask, tile)
        if p is not None and p.roi_input is not None:
            t = draw_gripper(highlight(t, p.roi_input), p.T_cam_grasp, p.width, crop.K_crop, S)
        bottom.append(labelled(t, f"from #{e.id}" if p is not None else f"#{e.id}: failed"))
    return sheet([top, bottom])
