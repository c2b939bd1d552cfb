"""A share of a dataset's views, decoded once into compact arrays for pairs made on the device.

The views of a share's objects are sorted by object and stored as the dataset stores them:
depth as uint16 in units of ``depth_resolution_m`` (0 off the object) and camera-frame normals
as int8 (x 127). Per view: the crop's intrinsics ``(fx, fy, cx, cy)`` (px), the pose
``T_cam_obj[:3]`` (m), the per-axis scale, the VD-NOC centre and extent (m), all float32.

Bytes a view of S x S px: ``5 S^2`` (depth 2, normals 3) + 104 (the per-view numbers) + 4 per
positive partner (+ 4 for the view itself); 20.6 KB at 64 px, 82 KB at 128 px before partners.

Positive partners follow :func:`render.pairs.is_positive_pair` exactly: for each object, the
view-by-view counts of shared visible surface points are one integer matmul of the unpacked
visibility bits, and ``both / min(|A|, |B|) > 0.5`` in float64 as the host rule computes it.
Each view's partners (and the view itself) are kept as a sorted list of the object's local view
numbers (CSR), so that a positive partner is one uniform pick and a same-object negative is the
``r``-th local number missing from that list.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from render.dataset import Dataset
from render.pairs import POSITIVE_OVERLAP

VIEW_NUMBERS_BYTES = 26 * 4  # intrinsics 4, pose 12, scale 3, centre 3, extent 3, object 1


@dataclasses.dataclass
class ViewShare:
    """Host arrays of one share (V views of O objects, E partner entries), ready to put on a device.

    Views are grouped by object: object ``o``'s views are ``object_start[o] + range(object_count[o])``.
    """

    depth_q: np.ndarray  # (V, S, S) uint16, depth / depth_resolution_m, 0 off the object
    normals_q: np.ndarray  # (V, S, S, 3) int8, unit normals x 127
    intrinsics: np.ndarray  # (V, 4) float32 fx, fy, cx, cy of the crop (px)
    pose: np.ndarray  # (V, 3, 4) float32 T_cam_obj[:3] (m)
    scale: np.ndarray  # (V, 3) float32 per-axis scale of the canonical object
    center: np.ndarray  # (V, 3) float32 VD-NOC centre (m, camera frame)
    extent: np.ndarray  # (V, 3) float32 VD-NOC extent (m)
    object_slot: np.ndarray  # (V,) int32 the view's object, 0..O-1
    sample_index: np.ndarray  # (V,) int32 the view's index in the dataset
    object_start: np.ndarray  # (O,) int32 first view of each object
    object_count: np.ndarray  # (O,) int32 views of each object
    partner_offsets: np.ndarray  # (V + 1,) int32 CSR offsets into partners
    partners: np.ndarray  # (E,) int32 sorted local view numbers: the partners and the view itself
    self_position: np.ndarray  # (V,) int32 where the view itself stands in its list
    anchors: np.ndarray  # (A,) int32 views with at least one partner, grouped by object
    anchor_start: np.ndarray  # (O,) int32 first anchor of each object
    anchor_count: np.ndarray  # (O,) int32 anchors of each object
    objects: tuple[int, ...]  # the dataset's object index of each slot


def view_bytes(crop_size: int) -> int:
    """Bytes of one view's images and numbers on the device (partners not counted)."""
    return 5 * crop_size * crop_size + VIEW_NUMBERS_BYTES


def overlap_partners(bits: np.ndarray, num_points: int) -> np.ndarray:
    """(n, n) bool: views a, b of one object whose visible overlap exceeds one half.

    ``bits`` (n, ceil(N / 8)) uint8 are the packed visibility bitsets; the rule and its float64
    arithmetic are :func:`render.pairs.visible_overlap`'s (``both / min``, 0 when a set is empty).
    """
    visible = np.unpackbits(bits, axis=1, count=num_points).astype(np.float32)
    both = visible @ visible.T  # exact: integer counts below 2^24
    counts = visible.sum(axis=1)
    smaller = np.minimum(counts[:, None], counts[None, :]).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        overlap = np.where(smaller > 0, both.astype(np.float64) / smaller, 0.0)
    return overlap > POSITIVE_OVERLAP


def views_of_objects(ds: Dataset, objects: Sequence[int]) -> dict[int, np.ndarray]:
    """Dataset indices of each object's views, in dataset order."""
    object_index = np.concatenate([_shard_meta(s)["object_index"] for s in ds.shards])
    return {int(k): np.flatnonzero(object_index == k) for k in objects}


def _shard_meta(shard) -> dict[str, np.ndarray]:
    len(shard)  # opens it and loads its meta
    return shard.meta


def decode_share(ds: Dataset, objects: Sequence[int]) -> ViewShare:
    """Decode every view of ``objects`` (dataset object indices) and find their partners."""
    by_object = views_of_objects(ds, objects)
    points = [int(o["num_surface_points"]) for o in ds.manifest["objects"]]
    S = ds.size
    order = np.concatenate([by_object[int(k)] for k in objects]).astype(np.int64)
    V = len(order)
    depth_q = np.zeros((V, S, S), np.uint16)
    normals_q = np.zeros((V, S, S, 3), np.int8)
    intrinsics = np.zeros((V, 4), np.float32)
    pose = np.zeros((V, 3, 4), np.float32)
    scale, center, extent = (np.zeros((V, 3), np.float32) for _ in range(3))
    slots = np.zeros(V, np.int32)
    counts = np.array([len(by_object[int(k)]) for k in objects], np.int32)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
    offsets, lists, self_position, anchors = [0], [], np.zeros(V, np.int32), []
    anchor_count = np.zeros(len(objects), np.int32)
    for slot, k in enumerate(objects):
        first = int(starts[slot])
        bits = []
        for local, g in enumerate(by_object[int(k)]):
            v = first + local
            shard, row = ds.locate(int(g))
            meta = shard.local_meta(row)
            images = shard.images(int(meta["sample_index"]))
            depth_q[v], normals_q[v] = images.depth_q, images.normals_q
            K = meta["K_crop"]
            intrinsics[v] = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
            pose[v] = meta["T_cam_obj"][:3]
            scale[v], center[v] = meta["scale"], meta["vdnoc_center"]
            extent[v] = meta["vdnoc_extent"]
            slots[v] = slot
            bits.append(images.visible_bits)
        positive = overlap_partners(np.stack(bits), points[int(k)])
        np.fill_diagonal(positive, True)  # the view itself: excluded from both kinds of pair
        for local in range(len(positive)):
            row = np.flatnonzero(positive[local]).astype(np.int32)
            lists.append(row)
            offsets.append(offsets[-1] + len(row))
            self_position[first + local] = int(np.searchsorted(row, local))
            if len(row) > 1:
                anchors.append(first + local)
                anchor_count[slot] += 1
    anchor_start = np.concatenate([[0], np.cumsum(anchor_count)[:-1]]).astype(np.int32)
    return ViewShare(
        depth_q=depth_q,
        normals_q=normals_q,
        intrinsics=intrinsics,
        pose=pose,
        scale=scale,
        center=center,
        extent=extent,
        object_slot=slots,
        sample_index=order.astype(np.int32),
        object_start=starts,
        object_count=counts,
        partner_offsets=np.asarray(offsets, np.int32),
        partners=np.concatenate(lists).astype(np.int32) if lists else np.zeros(0, np.int32),
        self_position=self_position,
        anchors=np.asarray(anchors, np.int32),
        anchor_start=anchor_start,
        anchor_count=anchor_count,
        objects=tuple(int(k) for k in objects),
    )


def share_objects(objects: Sequence[int], shares: int) -> list[list[int]]:
    """Objects dealt round-robin (sorted) into ``shares`` shares, one per data-parallel device."""
    ordered = sorted(int(k) for k in objects)
    return [ordered[s::shares] for s in range(shares)]


@dataclasses.dataclass(frozen=True)
class ShareSizes:
    """Array lengths every share of a run is padded to, bounds from the dataset's metadata alone
    (so that every window, device and process agrees without exchanging anything)."""

    views: int  # V: the most views of any share
    objects: int  # O: the most objects of any share
    partners: int  # E: a bound on the partner entries, sum of each object's views squared
    longest_list: int  # the most views of any one object (a partner list's bound)


def share_sizes(ds: Dataset, shares: Sequence[Sequence[int]]) -> ShareSizes:
    """The padded sizes that hold every share of ``shares`` (lists of dataset object indices)."""
    by_object = views_of_objects(ds, sorted({int(k) for s in shares for k in s}))
    counts = [[len(by_object[int(k)]) for k in s] for s in shares]
    return ShareSizes(
        views=max(sum(c) for c in counts),
        objects=max(len(c) for c in counts),
        partners=max(sum(n * n for n in c) for c in counts),
        longest_list=max(max(c) for c in counts),
    )


def padded(shares: Sequence[ViewShare], sizes: ShareSizes) -> dict[str, np.ndarray]:
    """The shares' arrays stacked on a leading share axis, each padded to ``sizes``.

    Padding is never drawn: counts bound every pick (``num_objects``, ``num_anchor_objects``).
    Objects without anchors are moved behind those with, so that a positive's object is a
    uniform pick among the first ``num_anchor_objects`` entries of ``anchor_objects``.
    """
    length = {"partners": sizes.partners, "partner_offsets": sizes.views + 1}
    length |= {k: sizes.objects for k in ("object_start", "object_count")}
    length |= {k: sizes.objects for k in ("anchor_start", "anchor_count")}
    fields = [f.name for f in dataclasses.fields(ViewShare) if f.name != "objects"]
    out: dict[str, np.ndarray] = {}
    for name in fields:
        arrays = [getattr(s, name) for s in shares]
        size = length.get(name, sizes.views)
        stacked = np.zeros((len(arrays), size, *arrays[0].shape[1:]), arrays[0].dtype)
        for k, a in enumerate(arrays):
            stacked[k, : len(a)] = a
        out[name] = stacked
    out["num_objects"] = np.array([len(s.objects) for s in shares], np.int32)
    anchor_objects = np.zeros((len(shares), sizes.objects), np.int32)
    for k, s in enumerate(shares):
        with_anchors = np.flatnonzero(s.anchor_count > 0)
        anchor_objects[k, : len(with_anchors)] = with_anchors
    out["anchor_objects"] = anchor_objects
    out["num_anchor_objects"] = np.array(
        [int((s.anchor_count > 0).sum()) for s in shares], np.int32
    )
    return out
