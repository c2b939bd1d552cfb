"""Shard files: many samples in one standard ZIP archive, written atomically, read at random.

Layout of ``shards/NNNNN.zip`` (format version ``FORMAT``):

- ``samples/<g>.bin`` (stored, or deflated when ``compress_level`` > 0): sample ``g``'s images as concatenated little-endian bytes:
  the object mask ``packbits(bool (S, S))``; for the M mask pixels in row-major order, depth
  ``uint16 (M,)`` in units of the manifest's ``depth_resolution_m`` and normals ``int8 (M, 3)``
  (unit normal x 127); then the visible surface points ``packbits(bool (N,))``.
- ``meta.npz``: the small per-sample arrays, stacked over the shard (:data:`META_FIELDS`).
- ``shard.json``: shard index, first sample and count, format version, config hash.

ZIP stores a CRC-32 per member, so a damaged file is detected on read. A writer fills
``NNNNN.zip.tmp-<host>-<pid>`` (render.tempfiles, through render.ziparchive) and renames it
into place after an fsync: a shard file that exists is complete. Every member carries the same
fixed time (``ZIP_TIME``), so a shard's bytes are a function of its samples alone, not of when it
was written.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from render.synth import RenderedSample
from render.tempfiles import fsync_dir, temp_path
from render.ziparchive import PERMISSIONS, ZipArchiveWriter

FORMAT = 1
ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # every member's timestamp (the earliest ZIP can store)

# name -> (dtype, per-sample shape)
META_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "sample_index": ("int64", ()),
    "object_index": ("int32", ()),
    "pose_index": ("int32", ()),
    "scale_index": ("int32", ()),
    "T_cam_obj": ("float64", (4, 4)),
    "scale": ("float64", (3,)),
    "vdnoc_center": ("float64", (3,)),
    "vdnoc_extent": ("float64", (3,)),
    "crop_box": ("float64", (4,)),
    "K_crop": ("float64", (3, 3)),
    "view": ("float64", (6,)),  # azimuth, elevation, roll (rad), distance (m), pixel u, v
    "visible_count": ("int32", ()),
}


class ShardError(RuntimeError):
    """A shard file that cannot be read; the message names it and how to regenerate it."""


def shard_name(index: int) -> str:
    return f"{index:05d}.zip"


def member_name(sample_index: int) -> str:
    return f"samples/{sample_index:09d}.bin"


@dataclass(frozen=True)
class EncodedImages:
    """Quantised images of one sample, as stored."""

    depth_q: np.ndarray  # (S, S) uint16, 0 off the object
    normals_q: np.ndarray  # (S, S, 3) int8, 0 off the object
    visible_bits: np.ndarray  # (ceil(N / 8),) uint8


def encode_images(sample: RenderedSample, depth_resolution_m: float) -> bytes:
    """Mask bits, then depth and normals of the mask's pixels only, then the visible bits (as
    render.synth packed them; ``depth_resolution_m`` is the manifest's, checked against theirs).
    """
    if sample.depth_resolution_m != depth_resolution_m:
        raise ValueError(
            f"sample {sample.index} holds depth in units of {sample.depth_resolution_m} m, not "
            f"the dataset's {depth_resolution_m} m: render it with the dataset's config"
        )
    return sample.images


def decode_images(blob: bytes, size: int, num_points: int | None = None) -> EncodedImages:
    """The images of one stored sample (``size`` = crop side S, ``num_points`` = the object's
    surface points N, checked when given).

    Raises:
        ValueError: the blob's length does not match its mask (or N).
    """
    n_mask = (size * size + 7) // 8
    if len(blob) < n_mask:
        raise ValueError(f"the sample holds {len(blob)} bytes, less than its {n_mask}-byte mask")
    mask = np.unpackbits(np.frombuffer(blob, np.uint8, n_mask), count=size * size).astype(bool)
    mask = mask.reshape(size, size)
    n = int(np.count_nonzero(mask))
    n_bits = len(blob) - n_mask - 5 * n
    if n_bits < 0 or (num_points is not None and n_bits != (num_points + 7) // 8):
        want = "" if num_points is None else f" + {(num_points + 7) // 8} visibility"
        raise ValueError(
            f"the sample holds {len(blob)} bytes, not {n_mask} mask + {5 * n} depth and normals"
            f"{want} bytes"
        )
    depth_q = np.zeros((size, size), dtype=np.uint16)
    depth_q[mask] = np.frombuffer(blob, "<u2", n, offset=n_mask)
    normals_q = np.zeros((size, size, 3), dtype=np.int8)
    normals_q[mask] = np.frombuffer(blob, np.int8, 3 * n, offset=n_mask + 2 * n).reshape(n, 3)
    bits = np.frombuffer(blob, np.uint8, offset=n_mask + 5 * n)
    return EncodedImages(depth_q, normals_q, bits)


def sample_meta(sample: RenderedSample, g: int) -> dict[str, np.ndarray]:
    v = sample.view
    return {
        "sample_index": np.int64(g),
        "object_index": np.int32(sample.index.object_index),
        "pose_index": np.int32(sample.index.pose_index),
        "scale_index": np.int32(sample.index.scale_index),
        "T_cam_obj": sample.T_cam_obj,
        "scale": sample.scale,
        "vdnoc_center": sample.vdnoc_center,
        "vdnoc_extent": sample.vdnoc_extent,
        "crop_box": sample.window.box,
        "K_crop": sample.K_crop,
        "view": np.array([v.azimuth, v.elevation, v.roll, v.distance, *v.pixel]),
        "visible_count": np.int32(sample.visible_count),
    }


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """``np.savez`` of ``arrays`` (in this order), every member at ``ZIP_TIME``."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=ZIP_TIME)
            info.external_attr = PERMISSIONS
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)
    return buf.getvalue()


class ShardWriter:
    """Collects samples of one shard and publishes the file atomically on :meth:`commit`.

    The samples go to ``temp_path(path)`` as they come; :meth:`abort` (or a failed commit)
    removes it, so a failure leaves neither a shard nor a temporary.
    """

    def __init__(self, path: Path, info: dict, compress_level: int) -> None:
        self.path = Path(path)
        self.info = dict(info)
        self.level = compress_level
        self.tmp = temp_path(self.path)
        self.tmp.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.tmp, "wb")  # noqa: SIM115 (closed by commit or abort)
        self._zip = ZipArchiveWriter(self._file, ZIP_TIME, self.level)
        self._meta: dict[str, list[np.ndarray]] = {k: [] for k in META_FIELDS}

    def add(self, g: int, blob: bytes, meta: dict[str, np.ndarray]) -> None:
        self._zip.write(member_name(g), blob)
        for key in META_FIELDS:
            self._meta[key].append(meta[key])

    def commit(self) -> None:
        try:
            meta = {k: np.asarray(v, dtype=META_FIELDS[k][0]) for k, v in self._meta.items()}
            self._zip.write("meta.npz", npz_bytes(meta))
            info = {**self.info, "format": FORMAT, "count": len(self._meta["sample_index"])}
            self._zip.write("shard.json", json.dumps(info, sort_keys=True).encode())
            self._zip.close()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self.tmp, self.path)
        except BaseException:
            self.abort()
            raise
        fsync_dir(self.path.parent)

    def abort(self) -> None:
        """Drop the shard: close the file (ignoring errors) and remove the temporary."""
        try:
            self._file.close()
        except Exception:  # closing flushes the buffer, which can fail as the adds did
            pass
        finally:
            self.tmp.unlink(missing_ok=True)


def _regenerate_hint(path: Path) -> str:
    return (
        f"delete {path} and rerun the same `python -m render.generate ...` command on this "
        "dataset directory: complete shards are kept, this one is regenerated"
    )


class ShardReader:
    """Random access to one shard. Opens lazily and again after a fork (per process).

    With ``expected`` (``{"shard": k, "first": g0, "count": n}``) and ``points_per_object`` (the
    manifest's surface point counts), opening checks that the shard is the one the manifest
    describes: its info, every meta field's dtype and shape, consecutive sample indices, object
    indices in range; reading a sample checks its byte count. Any mismatch is a
    :class:`ShardError` naming the file.
    """

    def __init__(
        self,
        path: Path,
        size: int,
        expected: dict | None = None,
        points_per_object: list[int] | None = None,
    ) -> None:
        self.path = Path(path)
        self.size = size
        self.expected = expected
        self.points_per_object = points_per_object
        self._pid: int | None = None
        self._zip: zipfile.ZipFile | None = None
        self.meta: dict[str, np.ndarray] = {}
        self.info: dict = {}

    def _bad(self, what: str) -> ShardError:
        return ShardError(f"shard {self.path} {what}: {_regenerate_hint(self.path)}")

    def _check(self, info: object, meta: dict[str, np.ndarray]) -> None:
        if not isinstance(info, dict):
            raise self._bad("has a shard.json that is not an object")
        count = info.get("count")
        if not isinstance(count, int) or isinstance(count, bool) or count < 0:
            raise self._bad(f"has no valid sample count in shard.json ({count!r})")
        if info.get("format") != FORMAT:
            raise self._bad(f"is format {info.get('format')!r}, this reader reads {FORMAT}")
        for key, (dtype, shape) in META_FIELDS.items():
            if key not in meta:
                raise self._bad(f"lacks the per-sample field {key!r} in meta.npz")
            value = meta[key]
            if value.dtype != np.dtype(dtype) or value.shape != (count, *shape):
                raise self._bad(
                    f"has meta field {key!r} of {value.dtype} {value.shape}, not "
                    f"{dtype} {(count, *shape)}"
                )
        if self.expected is not None:
            for key, want in self.expected.items():
                if info.get(key) != want:
                    raise self._bad(f"has {key} {info.get(key)!r} where the manifest says {want}")
            first = self.expected.get("first", info.get("first", 0))
            if not np.array_equal(meta["sample_index"], np.arange(first, first + count)):
                raise self._bad(f"does not hold samples {first}-{first + count - 1} in order")
        if self.points_per_object is not None:
            k = meta["object_index"]
            bad = (k < 0) | (k >= len(self.points_per_object))
            if bad.any():
                raise self._bad(
                    f"labels sample {int(meta['sample_index'][bad][0])} with object index "
                    f"{int(k[bad][0])}, not one of the manifest's 0-{len(self.points_per_object) - 1}"
                )

    def _open(self) -> zipfile.ZipFile:
        if self._zip is None or self._pid != os.getpid():
            if not self.path.is_file():
                raise ShardError(f"shard {self.path} is missing: {_regenerate_hint(self.path)}")
            try:
                zf = zipfile.ZipFile(self.path, "r")
                info = json.loads(zf.read("shard.json"))
                with np.load(io.BytesIO(zf.read("meta.npz")), allow_pickle=False) as z:
                    meta = {k: z[k] for k in z.files}
            except (zipfile.BadZipFile, KeyError, ValueError, OSError, EOFError, zlib.error) as err:
                raise ShardError(
                    f"shard {self.path} is corrupt or truncated ({type(err).__name__}: {err}): "
                    f"{_regenerate_hint(self.path)}"
                ) from err
            self._check(info, meta)
            self.info, self.meta = info, meta
            self._zip, self._pid = zf, os.getpid()
        return self._zip

    def __len__(self) -> int:
        self._open()
        return int(self.info["count"])

    def local_meta(self, local: int) -> dict[str, np.ndarray]:
        self._open()
        return {k: v[local] for k, v in self.meta.items()}

    def images(self, g: int) -> EncodedImages:
        zf = self._open()
        points = None
        if self.points_per_object is not None:
            local = g - int(self.meta["sample_index"][0]) if len(self.meta["sample_index"]) else -1
            if 0 <= local < len(self.meta["sample_index"]):
                points = self.points_per_object[int(self.meta["object_index"][local])]
        try:
            blob = zf.read(member_name(g))
            return decode_images(blob, self.size, points)
        except (zipfile.BadZipFile, KeyError, ValueError, OSError, EOFError, zlib.error) as err:
            raise ShardError(
                f"shard {self.path}: sample {g} is unreadable ({type(err).__name__}: {err}): "
                f"{_regenerate_hint(self.path)}"
            ) from err

    def verify(self) -> None:
        """Read every member and check its CRC (``zipfile.testzip``)."""
        bad = self._open().testzip()
        if bad is not None:
            raise ShardError(
                f"shard {self.path}: member {bad} fails its CRC check: "
                f"{_regenerate_hint(self.path)}"
            )
