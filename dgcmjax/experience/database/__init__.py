"""The persistent experience database: grasp experiences in SQLite, with exact descriptor k-NN.

A database is a directory holding ``experiences.sqlite`` (Python's stdlib ``sqlite3``):

- ``meta``: ``schema_version`` (:data:`SCHEMA_VERSION`), ``model_fingerprint`` (the model whose
  encoders made the descriptors and codes: they mean nothing to another model), ``descriptor_dim``
  (D), ``crop_size`` (S) and ``created`` (Unix seconds).
- ``experiences``: one row per :class:`~dgcmjax.experience.record.Experience`. Labels and scalars are
  columns; the descriptor is a raw little-endian float32 BLOB (so all N load in one query into an
  (N, D) matrix); the arrays (crops, ROI, poses, codes, skips, full image) are one ``.npz``
  BLOB each, with the contract's dtypes (masks bool), written by ``np.savez_compressed`` in
  older files and by :mod:`~dgcmjax.experience.database.npz` now (the same container deflated at
  level 1 rather than 6, so every version reads every row; it reads both). A row's
  ``outcome`` is "succeeded" or "failed" (a failed attempt kept as a negative experience,
  :mod:`dgcmjax.experience.failures`); a schema 1 file, made before outcomes were kept, is
  migrated when opened writable (every older row a success) and read so when opened read-only.

Groups are added whole and removed whole (:meth:`ExperienceDB.remove_group`). A *group* is one
grasp: the view as seen (``rotation_deg == 0``, first) and its rotated duplicates, written in one
transaction; every row's ``group`` is the id of its first row, and a random ``group_uid`` lets
:meth:`ExperienceDB.import_file` skip groups already present. Every row is validated before it is
written, by :meth:`~ExperienceDB.add_group` and :meth:`~ExperienceDB.import_file` alike (the same
checks, :func:`~dgcmjax.experience.database.rows.encode_group`), and :meth:`~ExperienceDB.check` runs them again on what is stored.

Durability and concurrency: WAL journal with ``synchronous=FULL``, so a committed group survives a
SIGKILL of the writer (and a power cut); a killed writer leaves no partial group. Readers (other
processes included) never block the writer and each call reads one consistent snapshot. Ids only
grow (they are never reused), so :meth:`ExperienceDB.knn` keeps a
:class:`~dgcmjax.experience.knn.DescriptorIndex` in memory and adds just the rows committed since
its last call; a removal (counted in ``meta``) makes it reload. A database whose directory or file
this process cannot write (a read-only medium, a copy without permissions) opens read-only.

Its command line is ``python -m dgcmjax.commands.experience_db`` (list, export, import, remove,
check).
"""

from dgcmjax.experience.database.errors import ExperienceDBError
from dgcmjax.experience.database.files import (
    BUSY_TIMEOUT_S,
    DB_FILE,
    OUTCOMES,
    SCHEMA_VERSION,
    file_counts,
    file_meta,
    writable,
)
from dgcmjax.experience.database.rows import validate_group
from dgcmjax.experience.database.store import ExperienceDB, GroupInfo

__all__ = [
    "BUSY_TIMEOUT_S",
    "DB_FILE",
    "OUTCOMES",
    "SCHEMA_VERSION",
    "ExperienceDB",
    "ExperienceDBError",
    "GroupInfo",
    "file_counts",
    "file_meta",
    "validate_group",
    "writable",
]
