"""A row's arrays blob: an ``.npz`` (a zip of ``.npy`` members) written and read directly.

Rows keep the container ``np.savez_compressed`` made from the first schema on, so every version
of dgcmjax reads every row (``np.load`` reads any of them). What this module changes is speed:

- :func:`write_npz` deflates at level :data:`DEFLATE_LEVEL` (1) rather than zlib's default 6:
  a row's blob grows by about 3 % and inflates about twice as fast.
- :func:`read_npz` reads the zip's central directory with ``struct``, inflates each member
  straight out of the blob with ``zlib`` (checking its CRC-32 and size, as ``zipfile`` does) and
  parses each ``.npy`` header once per distinct header (they repeat from row to row); it reads
  the blobs of either deflate level, ``np.savez_compressed``'s included (zip64 extra fields and
  all). About 5x faster than ``np.load`` on a row of the bundled model's shapes.
"""

from __future__ import annotations

import functools
import io
import struct
import zipfile
import zlib
from collections.abc import Collection

import numpy as np

DEFLATE_LEVEL = 1  # zlib level of new rows' members
_END = struct.Struct("<4s4H2LH")  # end of central directory record
_ENTRY = struct.Struct("<4s6H3L5H2L")  # central directory file header
_LOCAL = struct.Struct("<4s5H3L2H")  # local file header
_ZIP64_TAG = 0x0001
_NPY_MAGIC = b"\x93NUMPY"


def write_npz(arrays: dict[str, np.ndarray]) -> bytes:
    """The arrays as ``.npz`` bytes (member ``<name>.npy`` each, deflated at
    :data:`DEFLATE_LEVEL`); ``np.load`` reads them back."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED, compresslevel=DEFLATE_LEVEL) as zf:
        for name, value in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, member.getvalue(), compresslevel=DEFLATE_LEVEL)
    return buffer.getvalue()


def _zip64_sizes(extra: bytes, sizes: list[int]) -> list[int]:
    """``sizes`` (uncompressed, compressed, local header offset) with every 0xFFFFFFFF one
    replaced from the entry's zip64 extra field, in that order (the zip specification)."""
    at = 0
    while at + 4 <= len(extra):
        tag, length = struct.unpack_from("<2H", extra, at)
        if tag == _ZIP64_TAG:
            values = iter(struct.unpack_from(f"<{length // 8}Q", extra, at + 4))
            return [next(values) if s == 0xFFFFFFFF else s for s in sizes]
        at += 4 + length
    return sizes


def _members(blob: bytes) -> dict[str, tuple[int, int, int, int, int]]:
    """Member name -> (method, crc, compressed size, size, data offset) of a zip held in
    ``blob``; ValueError when it is no zip of this kind."""
    end = blob.rfind(b"PK\x05\x06", max(0, len(blob) - 22 - 0xFFFF))
    if end < 0 or end + _END.size > len(blob):
        raise ValueError("not an npz (no zip end record)")
    *_, count, _, directory, _ = _END.unpack_from(blob, end)
    members = {}
    at = directory
    for _ in range(count):
        entry = _ENTRY.unpack_from(blob, at)
        if entry[0] != b"PK\x01\x02":
            raise ValueError("not an npz (bad zip directory entry)")
        flags, method, crc = entry[3], entry[4], entry[7]
        name_len, extra_len, comment_len = entry[10], entry[11], entry[12]
        name_at = at + _ENTRY.size
        name = blob[name_at : name_at + name_len].decode()
        extra = blob[name_at + name_len : name_at + name_len + extra_len]
        size, packed, offset = _zip64_sizes(extra, [entry[9], entry[8], entry[16]])
        if flags & 0x1:
            raise ValueError(f"npz member {name} is encrypted")
        local = _LOCAL.unpack_from(blob, offset)
        if local[0] != b"PK\x03\x04":
            raise ValueError(f"npz member {name}: bad local header")
        start = offset + _LOCAL.size + local[9] + local[10]
        members[name] = (method, crc, packed, size, start)
        at = name_at + name_len + extra_len + comment_len
    return members


@functools.lru_cache(maxsize=256)
def _npy_header(header: bytes) -> tuple[np.dtype, tuple[int, ...], bool]:
    """(dtype, shape, fortran order) of an ``.npy`` version 1 or 2 header (magic, version,
    length and dict): numpy's own parser, run once per distinct header."""
    fp = io.BytesIO(header[8:])
    read = (
        np.lib.format.read_array_header_1_0
        if header[6] == 1
        else np.lib.format.read_array_header_2_0
    )
    shape, fortran, dtype = read(fp)
    return dtype, shape, fortran


def _npy_array(data: bytes) -> np.ndarray:
    """The array of one ``.npy`` file's bytes (a writeable copy; Python objects refused)."""
    if data[:6] != _NPY_MAGIC:
        raise ValueError("npz member is no .npy file")
    if data[6] not in (1, 2):  # (version 3, utf-8 field names: numpy's reader, uncached)
        return np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)
    length_format = "<H" if data[6] == 1 else "<I"
    start = 8 + struct.calcsize(length_format) + struct.unpack_from(length_format, data, 8)[0]
    dtype, shape, fortran = _npy_header(bytes(data[:start]))
    if dtype.hasobject:
        raise ValueError("npz member holds Python objects (not allowed)")
    count = int(np.prod(shape, dtype=np.int64))
    if len(data) - start != count * dtype.itemsize:
        raise ValueError(f"npz member holds {len(data) - start} bytes of data for {shape} {dtype}")
    flat = np.frombuffer(data, dtype, count, start)
    return flat.reshape(shape, order="F" if fortran else "C").copy(order="K")


def read_npz(blob: bytes, skip: Collection[str] = ()) -> dict[str, np.ndarray]:
    """The arrays of ``.npz`` bytes by name (``<name>.npy`` members), as ``np.load`` gives them,
    leaving out the names in ``skip`` (never inflated). ValueError when the blob is no npz, a
    member fails its CRC or size, or a member is no plain ``.npy`` array."""
    if not isinstance(blob, bytes):
        raise ValueError(f"an npz is bytes, got {type(blob).__name__}")
    try:
        arrays = {}
        for member, (method, crc, packed, size, start) in _members(blob).items():
            name = member.removesuffix(".npy")
            if name not in skip:
                arrays[name] = _npy_array(_inflated(blob, member, method, packed, start, size, crc))
        return arrays
    except (struct.error, zlib.error, IndexError) as e:
        raise ValueError(f"not a readable npz ({type(e).__name__}: {e})") from e


def _inflated(
    blob: bytes, member: str, method: int, packed: int, start: int, size: int, crc: int
) -> bytes:
    """The bytes of one zip member (stored or deflated), checked against its size and CRC-32."""
    raw = memoryview(blob)[start : start + packed]
    if method == zipfile.ZIP_DEFLATED:
        data = zlib.decompress(raw, -15, max(size, 1))
    elif method == zipfile.ZIP_STORED:
        data = bytes(raw)
    else:
        raise ValueError(f"npz member {member} uses zip compression method {method}")
    if len(data) != size or zlib.crc32(data) != crc:
        raise ValueError(f"npz member {member} is corrupt (size or CRC-32 mismatch)")
    return data
