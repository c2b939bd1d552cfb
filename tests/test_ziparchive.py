"""The shard archive writer against Python's zipfile: the same bytes, readable, limits refused."""

import io
import zipfile

import numpy as np
import pytest

from render.shards import ZIP_TIME
from render.ziparchive import MAX_MEMBERS, PERMISSIONS, ZipArchiveWriter, ZipTooLarge

MEMBERS = {
    "samples/000000000.bin": np.random.default_rng(0).integers(0, 256, 15000, np.uint8).tobytes(),
    "samples/000000001.bin": b"",
    "samples/000000002.bin": bytes(4000),
    "shard.json": b'{"count": 3}',
}


def zipfile_archive(level: int) -> bytes:
    buf = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if level else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", method) as zf:
        for name, data in MEMBERS.items():
            info = zipfile.ZipInfo(name, date_time=ZIP_TIME)
            info.compress_type = method
            info.external_attr = PERMISSIONS
            info.create_system = 3
            zf.writestr(info, data, compresslevel=level or None)
    return buf.getvalue()


def our_archive(level: int) -> bytes:
    buf = io.BytesIO()
    writer = ZipArchiveWriter(buf, ZIP_TIME, level)
    for name, data in MEMBERS.items():
        writer.write(name, data)
    writer.close()
    return buf.getvalue()


@pytest.mark.parametrize("level", [0, 1, 6])
def test_archive_is_zipfiles_byte_for_byte_and_reads_back(level):
    ours = our_archive(level)
    assert ours == zipfile_archive(level)
    with zipfile.ZipFile(io.BytesIO(ours)) as zf:
        assert zf.testzip() is None
        assert {name: zf.read(name) for name in zf.namelist()} == MEMBERS
        assert {i.date_time for i in zf.infolist()} == {ZIP_TIME}


def test_member_beyond_zips_count_limit_is_refused():
    writer = ZipArchiveWriter(io.BytesIO(), ZIP_TIME)
    for k in range(MAX_MEMBERS):
        writer.write(f"{k}", b"")
    with pytest.raises(ZipTooLarge, match="fewer samples a shard"):
        writer.write("one more", b"")
