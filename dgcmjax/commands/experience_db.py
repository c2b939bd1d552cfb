"""Inspect and move experience databases (:mod:`dgcmjax.experience.database`).

python -m dgcmjax.commands.experience_db list DIR [--json]
python -m dgcmjax.commands.experience_db export DIR OUT
python -m dgcmjax.commands.experience_db import FILE DIR
python -m dgcmjax.commands.experience_db remove DIR GROUP [GROUP ...]
python -m dgcmjax.commands.experience_db check DIR

Labels are printed escaped (``\n``, ``\x1b``) where they hold control characters, so a stored
name can never move the cursor or recolour the terminal.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dgcmjax.experience.database import (
    DB_FILE,
    ExperienceDB,
    ExperienceDBError,
    GroupInfo,
    file_counts,
    file_meta,
)


def _format_time(unix_s: float) -> str:
    """Unix seconds as UTC ``YYYY-MM-DD HH:MM:SSZ``."""
    return time.strftime("%Y-%m-%d %H:%M:%SZ", time.gmtime(unix_s))


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """Left-aligned text columns."""
    widths = [max(len(str(c)) for c in col) for col in zip(header, *rows, strict=True)]
    return "\n".join(_row_text(line, widths) for line in (header, *rows))


def shown(text: str) -> str:
    """``text`` with every non-printable character escaped as Python writes it (``\n``,
    ``\x1b``, ``\u202e``): safe to print to a terminal, still readable."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _row_text(cells: Sequence[str], widths: Sequence[int]) -> str:
    """One line of :func:`_table`."""
    return "  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip()


def _list_text(db: ExperienceDB, groups: list[GroupInfo], summary: dict[str, Any]) -> str:
    """The ``list`` command's text: a header line, the groups, the per-class totals, sources."""
    head = (
        f"{shown(str(db.path.parent))}: model {shown(db.model_fingerprint)}, "
        f"descriptor_dim {db.descriptor_dim}, "
        f"crop_size {db.crop_size}, {summary['groups']} groups, {summary['rows']} rows"
    )
    rows = [
        (
            str(g.group),
            shown(g.class_name or "-"),
            shown(g.object_id or "-"),
            shown(g.source),
            g.outcome,
            ",".join(f"{r:g}" for r in g.rotations),
            f"{g.width:.4f}",
            _format_time(g.created),
        )
        for g in groups
    ]
    header = (
        "group",
        "class",
        "object",
        "source",
        "outcome",
        "rotations_deg",
        "width_m",
        "created",
    )
    totals = [
        (shown(name), str(c["groups"]), str(c["rows"])) for name, c in summary["classes"].items()
    ]
    totals.append(("total", str(summary["groups"]), str(summary["rows"])))
    sources = ", ".join(f"{shown(k)} {v}" for k, v in summary["sources"].items()) or "-"
    outcomes = ", ".join(f"{k} {v}" for k, v in summary["outcomes"].items())
    parts = [head, "", _table(header, rows), "", _table(("class", "groups", "rows"), totals)]
    return "\n".join([*parts, "", f"sources (groups): {sources}", f"outcomes (groups): {outcomes}"])


def _cmd_list(args: argparse.Namespace) -> int:
    with ExperienceDB.open(args.dir, readonly=True) as db:
        groups = db.groups()
        summary = db.summary(groups)
        if args.json:
            print(
                json.dumps({"summary": summary, "groups": [dataclasses.asdict(g) for g in groups]})
            )
        else:
            print(_list_text(db, groups, summary))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    with ExperienceDB.open(args.dir, readonly=True) as db:
        out = db.export(args.out)
    rows, groups = file_counts(out)
    print(f"exported {groups} groups ({rows} rows) of {args.dir} to {out}")
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    existed = (args.dir / DB_FILE).exists()
    meta = file_meta(args.file)
    # open_or_create: two imports racing into a new DIR share the one database made first.
    db = ExperienceDB.open_or_create(
        args.dir, meta["model_fingerprint"], int(meta["descriptor_dim"]), int(meta["crop_size"])
    )
    if not existed:
        print(f"new database {db.path} for model {db.model_fingerprint}")
    with db:
        n = db.import_file(args.file)
        total = len(db.groups())
    print(f"imported {n} groups from {args.file} into {args.dir} (now {total} groups)")
    return 0


def _cmd_remove(args: argparse.Namespace) -> int:
    with ExperienceDB.open(args.dir) as db:
        for group in args.groups:
            rows = db.remove_group(group)
            print(f"removed group {group} ({rows} rows) from {args.dir}")
        total = len(db.groups())
    print(f"{args.dir} now holds {total} groups")
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    with ExperienceDB.open(args.dir, readonly=True) as db:
        db.check()
        groups = len(db.groups())
    print(f"{args.dir}: ok ({groups} groups, every row valid)")
    return 0


def _parser() -> argparse.ArgumentParser:
    """The command line: ``list``, ``export``, ``import``, ``remove``, ``check``."""
    parser = argparse.ArgumentParser(
        prog="python -m dgcmjax.commands.experience_db",
        description="Inspect and move experience databases.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("list", help="the stored grasps and per-class totals")
    p.add_argument("dir", type=Path, help="database directory")
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    p.set_defaults(run=_cmd_list)
    p = sub.add_parser("export", help="a consistent single-file snapshot")
    p.add_argument("dir", type=Path, help="database directory")
    p.add_argument("out", type=Path, help="file to write (replaced atomically)")
    p.set_defaults(run=_cmd_export)
    p = sub.add_parser("import", help="merge an exported file's groups (DIR created if absent)")
    p.add_argument("file", type=Path, help="exported database file (or a database directory)")
    p.add_argument("dir", type=Path, help="database directory to merge into")
    p.set_defaults(run=_cmd_import)
    p = sub.add_parser("remove", help="delete stored grasps (groups, by the ids `list` shows)")
    p.add_argument("dir", type=Path, help="database directory")
    p.add_argument("groups", type=int, nargs="+", metavar="GROUP", help="group id")
    p.set_defaults(run=_cmd_remove)
    p = sub.add_parser("check", help="integrity, whole groups and every row's validity")
    p.add_argument("dir", type=Path, help="database directory")
    p.set_defaults(run=_cmd_check)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns the exit status (2 with a message on a database error)."""
    args = _parser().parse_args(argv)
    try:
        return args.run(args)
    except ExperienceDBError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
