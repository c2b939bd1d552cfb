"""A lean writer of standard ZIP archives: stored or deflated members, one fixed time, no ZIP64.

A shard holds one member a sample, and ``zipfile.ZipFile.writestr`` costs about 40 us a member
here (a ``ZipInfo``, a lock, and a seek back to patch every local header once the CRC is known).
This writer knows each member's bytes before it writes the header, so a member is one CRC and
one write. Its archives are byte for byte those of ``zipfile`` given ``ZipInfo(name, time)``
with ``0o644`` permissions and a Unix origin (a test holds it to that), and ``zipfile`` reads
them.
"""

from __future__ import annotations

import struct
import zipfile
import zlib
from typing import BinaryIO

# zipfile's own record layouts, signatures and method codes.
LOCAL_HEADER = struct.Struct(zipfile.structFileHeader)
CENTRAL_HEADER = struct.Struct(zipfile.structCentralDir)
END_RECORD = struct.Struct(zipfile.structEndArchive)
VERSION = zipfile.DEFAULT_VERSION  # 20: "version needed to extract" of stored, deflated members
UNIX = 3  # "version made by" host system (zipfile's on anything but Windows)
PERMISSIONS = 0o644 << 16  # external attributes: a regular file, rw-r--r--
MAX_MEMBERS = 0xFFFF  # beyond these an archive needs ZIP64, which this writer does not write
MAX_BYTES = 0xFFFFFFFF


class ZipTooLarge(ValueError):
    """The archive would need ZIP64 (over 65,535 members or 4 GiB)."""


def dos_time(date_time: tuple[int, int, int, int, int, int]) -> tuple[int, int]:
    """(time, date) fields of a ZIP header for ``(year, month, day, hour, minute, second)``."""
    year, month, day, hour, minute, second = date_time
    return hour << 11 | minute << 5 | second // 2, (year - 1980) << 9 | month << 5 | day


class ZipArchiveWriter:
    """Appends members to an open binary file; :meth:`close` writes the central directory.

    ``compress_level`` 0 stores members, 1-9 deflates them (raw deflate, as ``zipfile`` does).
    """

    def __init__(
        self,
        fp: BinaryIO,
        date_time: tuple[int, int, int, int, int, int],
        compress_level: int = 0,
    ) -> None:
        self.fp = fp
        self.time, self.date = dos_time(date_time)
        self.level = compress_level
        self.method = zipfile.ZIP_DEFLATED if compress_level > 0 else zipfile.ZIP_STORED
        self.offset = 0
        self.central: list[bytes] = []

    def write(self, name: str, data: bytes) -> None:
        """One member ``name`` (ASCII) holding ``data``."""
        crc = zlib.crc32(data)
        size = len(data)
        if self.method == zipfile.ZIP_DEFLATED:
            deflate = zlib.compressobj(self.level, zlib.DEFLATED, -15)
            data = deflate.compress(data) + deflate.flush()
        encoded = name.encode("ascii")
        member = LOCAL_HEADER.size + len(encoded) + len(data)
        if len(self.central) >= MAX_MEMBERS or self.offset + member > MAX_BYTES:
            raise ZipTooLarge(
                f"{getattr(self.fp, 'name', 'the archive')} would exceed ZIP's 65,535 members "
                "or 4 GiB without ZIP64: write fewer samples a shard"
            )
        # version needed, reserved, flags, then what both headers say of the member
        common = (VERSION, 0, 0, self.method, self.time, self.date, crc, len(data), size)
        common += (len(encoded),)
        self.fp.write(LOCAL_HEADER.pack(zipfile.stringFileHeader, *common, 0) + encoded + data)
        # made by (version, host); no extra field, comment, disk number or internal attributes
        made_by = (VERSION, UNIX)
        entry = CENTRAL_HEADER.pack(
            zipfile.stringCentralDir, *made_by, *common, 0, 0, 0, 0, PERMISSIONS, self.offset
        )
        self.central.append(entry + encoded)
        self.offset += member

    def close(self) -> None:
        """Write the central directory and the end record (the file stays open)."""
        directory = b"".join(self.central)
        if self.offset + len(directory) > MAX_BYTES:
            raise ZipTooLarge("the archive's central directory would end beyond 4 GiB")
        count = len(self.central)
        end = END_RECORD.pack(
            zipfile.stringEndArchive, 0, 0, count, count, len(directory), self.offset, 0
        )
        self.fp.write(directory + end)
