"""A model file cut into parts of bounded size, and joined again (numpy only).

For transports that carry files of at most so many bytes (an accelerator machine hands back at
most 16 MiB a file): :func:`split` deals the file's arrays into ``<stem>.part-K-of-N.npz`` files,
each a compressed ``.npz`` of whole arrays under ``max_bytes``; :func:`join` checks that all N
are there, once each, and writes the original arrays back into one model file.
"""

from __future__ import annotations

import io
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

PART = re.compile(r"\.part-(\d+)-of-(\d+)\.npz$")
_KEY = "__part__"  # (K, N) in every part


class PartsError(ValueError):
    """Parts that do not make one model file; the message says which are missing or extra."""


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def split(path: str | Path, max_bytes: int, out_dir: str | Path | None = None) -> list[Path]:
    """Cut the ``.npz`` at ``path`` into parts under ``max_bytes`` each (greedy, arrays whole);
    the original stays. Raises :class:`PartsError` for an array that alone exceeds the bound."""
    path = Path(path)
    out_dir = Path(out_dir) if out_dir else path.parent
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    # A compressed .npz compresses each member alone: a part's size is its members' sizes plus
    # a zip header each (under 1 KiB), so whole arrays are dealt by their own compressed size.
    header = 1024
    groups: list[dict[str, np.ndarray]] = [{}]
    used = header
    for name, array in arrays.items():
        size = len(_npz_bytes({name: array})) + header
        if size + header > max_bytes:
            raise PartsError(f"array {name} of {path} takes {size} bytes, over {max_bytes}")
        if groups[-1] and used + size > max_bytes:
            groups.append({})
            used = header
        groups[-1][name] = array
        used += size
    written = []
    for k, group in enumerate(groups):
        part = out_dir / f"{path.stem}.part-{k}-of-{len(groups)}.npz"
        part.write_bytes(_npz_bytes({**group, _KEY: np.array([k, len(groups)])}))
        written.append(part)
    return written


def join(parts: Sequence[str | Path], out: str | Path) -> Path:
    """Write the model file that ``parts`` (every part of one split, any order) were cut from."""
    from render.tempfiles import replace_atomic

    seen: dict[int, dict[str, np.ndarray]] = {}
    total = None
    for p in map(Path, parts):
        with np.load(p, allow_pickle=False) as z:
            if _KEY not in z.files:
                raise PartsError(f"{p} is not a part of a split model file (no {_KEY})")
            k, n = (int(x) for x in z[_KEY])
            if total not in (None, n):
                raise PartsError(f"{p} is part {k} of {n}, the others are of {total}")
            if k in seen:
                raise PartsError(f"part {k} of {n} is given twice ({p})")
            total = n
            seen[k] = {name: z[name] for name in z.files if name != _KEY}
    if total is None:
        raise PartsError("no parts given")
    missing = sorted(set(range(total)) - set(seen))
    if missing:
        raise PartsError(f"parts {missing} of {total} are missing")
    arrays = {name: a for k in range(total) for name, a in seen[k].items()}
    replace_atomic(Path(out), _npz_bytes(arrays))
    return Path(out)
