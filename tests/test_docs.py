"""The documentation's promises: the README is a short guide with the map of the code near its
top, every command that README.md and docs/*.md show names a module or script that exists and
whose ``--help`` exits 0, their relative links resolve, and docs/ states the present (no dates,
no "today", no issue numbers)."""

from __future__ import annotations

import ast
import concurrent.futures
import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_MAX_BYTES = 15_000
MAP_HEADING = "## Where things live"
MAP_BEFORE_LINE = 60
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
# Not this suite's to police: the reliability record keeps its own dated history of promises.
DATED_EXEMPT = {ROOT / "docs" / "reliability.md"}
SUBCOMMAND_SCRIPTS = {"evaluate.py"}  # scripts whose first argument names a subcommand

FENCE = re.compile(r"^```[^\n]*\n(.*?)^```[ \t]*$", re.M | re.S)
INLINE = re.compile(r"`([^`\n]+(?:\n[^`\n]+)*)`")  # inline code, which may wrap over lines
COMMAND = re.compile(
    r"(?:^|(?<=[\s;&|(]))(?:[\w./-]*/)?python3?\s+"
    r"(?:-m\s+(?P<module>[A-Za-z_][\w.]*)|(?P<script>[\w./-]+\.py)(?:\s+(?P<sub>[a-z][\w-]*))?)"
)
UNDATED = re.compile(
    r"20[0-9]{2}-[0-9]{2}-[0-9]{2}|(?i:\btoday\b|this session)|[Ii]ssue [0-9]|#[0-9]{2}"
)
DATED_HEADING = re.compile(r"^#{1,6} .*\b(?:19|20)[0-9]{2}\b", re.M)
LINK = re.compile(r"\]\((?!https?:|mailto:)([^)\s]+)\)")


def code_lines(text: str) -> list[str]:
    """The code of a markdown text, one command line each: the lines of its fenced blocks (with
    backslash continuations joined) and its inline code (wrapped lines joined)."""
    lines = []
    for block in FENCE.findall(text):
        lines += re.sub(r"\\\n", " ", block).splitlines()
    prose = FENCE.sub("", text)
    return lines + [span.replace("\n", " ") for span in INLINE.findall(prose)]


Command = tuple[str, str, "str | None"]


def command_flags(text: str) -> dict[Command, set[str]]:
    """``(kind, name, subcommand)`` of every ``python -m MODULE`` and ``python SCRIPT.py [SUB]``
    in the code of a markdown text, with the long flags written after it (``--config.<field>``
    overrides left out); kind is "module" or "script", SUB only for the scripts that take one
    (``evaluate.py trials``)."""
    found: dict[Command, set[str]] = {}
    for line in code_lines(text):
        matches = list(COMMAND.finditer(line))
        for m, after in zip(matches, [*matches[1:], None], strict=False):
            if m["module"]:
                key: Command = ("module", m["module"], None)
            else:
                script = m["script"].removeprefix("./")
                sub = m["sub"] if Path(script).name in SUBCOMMAND_SCRIPTS else None
                key = ("script", script, sub)
            rest = re.split(r"[;|#]|&&", line[m.end() : after.start() if after else None])[0]
            flags = set(re.findall(r"(?<![\w.-])--[a-z][\w-]*(?![\w.])", rest))
            found.setdefault(key, set()).update(flags)
    return found


def commands_in(text: str) -> set[Command]:
    return set(command_flags(text))


def exists(kind: str, name: str) -> bool:
    """Whether a module (this project's or an installed one) or a script under ROOT exists."""
    if kind == "script":
        return (ROOT / name).is_file()
    if not re.fullmatch(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*", name):
        return False
    local = ROOT.joinpath(*name.split("."))
    if local.with_suffix(".py").is_file() or (local / "__main__.py").is_file():
        return True
    if (ROOT / name.split(".")[0]).is_dir():  # one of ours, not found above
        return False
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


def missing(commands: set[tuple[str, str, str | None]]) -> list[str]:
    return sorted(name for kind, name, _ in commands if not exists(kind, name))


# Runs ``--help`` of one module or script, once per argv list, in one process; prints JSON.
HELP_RUNNER = r"""
import contextlib, io, json, runpy, sys
kind, target, argvs = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
results = []
for argv in argvs:
    sys.argv = [target, *argv]
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            if kind == "module":
                runpy.run_module(target, run_name="__main__", alter_sys=True)
            else:
                runpy.run_path(target, run_name="__main__")
        code = 0
    except SystemExit as exit:
        code = 0 if exit.code is None else exit.code if isinstance(exit.code, int) else 1
    results.append({"argv": argv, "code": code, "help": out.getvalue()})
print(json.dumps(results))
"""


def run_helps(kind: str, target: str, argvs: list[list[str]], flags=None) -> list[str]:
    """The failures of ``target ARGV --help`` for each argv: a nonzero exit, no usage text, or a
    flag of ``flags[k]`` (those the docs write after argv k) that the help does not name."""
    env = dict(os.environ, DGCMJAX_ALLOCATOR="system", JAX_PLATFORMS="cpu")
    try:
        done = subprocess.run(
            [sys.executable, "-c", HELP_RUNNER, kind, target, json.dumps(argvs)],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
    except subprocess.TimeoutExpired:
        return [f"{target}: --help ran past 120 s"]
    if done.returncode:
        return [f"{target}: exit {done.returncode}: {done.stderr.strip()[-600:]}"]
    failures = []
    for k, r in enumerate(json.loads(done.stdout.strip().splitlines()[-1])):
        shown = f"{target} {' '.join(r['argv'])}"
        if r["code"] != 0 or "usage:" not in r["help"]:
            failures.append(f"{shown}: exit {r['code']}, usage shown: {'usage:' in r['help']}")
        named = set(re.findall(r"--[a-z][\w-]*", r["help"]))
        unknown = sorted(set(flags[k] if flags else ()) - named)
        if unknown:
            failures.append(f"{shown}: the docs write {', '.join(unknown)}, which it does not name")
    return failures


def all_commands() -> dict[Path, dict[Command, set[str]]]:
    return {page: command_flags(page.read_text()) for page in PAGES}


def test_readme_is_a_short_guide_with_the_map_near_its_top():
    size = README.stat().st_size
    assert size <= README_MAX_BYTES, f"README.md is {size} bytes, more than {README_MAX_BYTES}"
    lines = README.read_text().splitlines()
    assert MAP_HEADING in lines, f"README.md has no {MAP_HEADING!r} heading"
    line = lines.index(MAP_HEADING) + 1
    assert line < MAP_BEFORE_LINE, f"{MAP_HEADING!r} is line {line}, not before {MAP_BEFORE_LINE}"


def test_every_documented_command_exists_and_runs_its_help():
    per_page = all_commands()
    absent = {page.name: missing(set(found)) for page, found in per_page.items()}
    assert not any(absent.values()), f"commands naming no module or script: {absent}"
    targets: dict[tuple[str, str], dict[str | None, set[str]]] = {}
    for found in per_page.values():
        for (kind, name, sub), flags in found.items():
            targets.setdefault((kind, name), {}).setdefault(sub, set()).update(flags)
    assert ("module", "render.generate") in targets and ("script", "train.py") in targets

    def check(item) -> list[str]:
        (kind, name), subs = item
        order = sorted(subs, key=str)
        argvs = [[sub, "--help"] if sub else ["--help"] for sub in order]
        return run_helps(kind, name, argvs, [subs[sub] for sub in order])

    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        failed = [f for each in pool.map(check, targets.items()) for f in each]
    assert not failed, "\n".join(failed)


def test_the_command_parser_finds_every_form_a_renamed_module_and_a_renamed_flag(tmp_path):
    text = """
```bash
.venv/bin/python -m render.generate --config configs/data/smoke.py \\
    --out data/smoke  # --not-a-flag
DGCMJAX_ALLOCATOR=system python -m dgcmjax.commands.bench_train --config X --config.steps=2
for m in a b; do
  .venv/bin/python evaluate.py trials --method $m && python -m pytest -q
done
```
Then `python -m
dgcmjax.commands.export_model --join OUT/model.part-*.npz` and `python train.py ...`, and
`python evaluate.py` alone; `dgcmjax.commands.view` is a name, not a command.
"""
    assert command_flags(text) == {
        ("module", "render.generate", None): {"--config", "--out"},
        ("module", "dgcmjax.commands.bench_train", None): {"--config"},
        ("module", "dgcmjax.commands.export_model", None): {"--join"},
        ("script", "evaluate.py", "trials"): {"--method"},
        ("module", "pytest", None): set(),
        ("script", "evaluate.py", None): set(),
        ("script", "train.py", None): set(),
    }
    # The README with a module and a script renamed: both are reported, nothing else.
    planted = tmp_path / "README.md"
    readme = README.read_text()
    assert "dgcmjax.commands.propose " in readme and "python train.py" in readme
    planted.write_text(
        readme.replace("dgcmjax.commands.propose ", "dgcmjax.commands.propose_grasps ").replace(
            "python train.py", "python trainer.py"
        )
    )
    assert missing(commands_in(planted.read_text())) == [
        "dgcmjax.commands.propose_grasps",
        "trainer.py",
    ]
    assert missing(commands_in(readme)) == []
    assert run_helps("module", "dgcmjax.commands.propose_grasps", [["--help"]])
    # A flag renamed in the docs is one the command's --help does not name.
    flags = command_flags(readme.replace("--intrinsics", "--intrinsic"))
    wrong = flags[("module", "dgcmjax.commands.propose", None)]
    assert "--intrinsic" in wrong
    failures = run_helps("module", "dgcmjax.commands.propose", [["--help"]], [wrong])
    assert len(failures) == 1 and "--intrinsic," in failures[0] + ","


def test_docs_state_the_present():
    found = []
    for page in PAGES:
        if page in DATED_EXEMPT:
            continue
        text = page.read_text()
        for n, line in enumerate(text.splitlines(), 1):
            if UNDATED.search(line):
                found.append(f"{page.relative_to(ROOT)}:{n}: {line.strip()}")
        found += [
            f"{page.relative_to(ROOT)}: dated heading {h!r}" for h in DATED_HEADING.findall(text)
        ]
    for config in sorted((ROOT / "configs").rglob("*.py")):
        for n, line in enumerate(config.read_text().splitlines(), 1):
            if UNDATED.search(line):
                found.append(f"{config.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not found, "\n".join(found)


def test_every_config_loads_comments_its_fields_and_names_its_command():
    from configs.loader import load_config

    uncommented, unnamed = [], []
    configs = sorted(p for p in (ROOT / "configs").glob("*/*.py") if p.name != "__init__.py")
    assert len(configs) >= 10
    for path in configs:
        rel = path.relative_to(ROOT).as_posix()
        load_config(path)
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        if f"--config {rel}" not in doc:
            unnamed.append(rel)
        lines = path.read_text().splitlines()
        for n, line in enumerate(lines):
            field = re.match(r"\s+c\.[\w.]+ = ", line)
            if field and "#" not in line and not lines[n - 1].strip().startswith("#"):
                uncommented.append(f"{rel}:{n + 1}: {line.strip()}")
    assert not unnamed, f"config docstrings without the command that runs them: {unnamed}"
    assert not uncommented, "config fields without a comment:\n" + "\n".join(uncommented)


def anchor(heading: str) -> str:
    """GitHub's anchor of a markdown heading's text."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_relative_links_resolve():
    broken = []
    for page in PAGES:
        for target in LINK.findall(FENCE.sub("", page.read_text())):
            path, _, fragment = target.partition("#")
            file = (page.parent / path).resolve() if path else page
            if not file.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
            elif fragment and file.suffix == ".md":
                headings = re.findall(r"^#{1,6} (.+)$", FENCE.sub("", file.read_text()), re.M)
                if fragment not in {anchor(h) for h in headings}:
                    broken.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, "\n".join(broken)
