"""The architecture's imports: ``render`` <- ``dgcmjax`` <- ``robot``, no cycles, no upward imports.

Every import statement of every module (top-level or inside a function, and under
``TYPE_CHECKING`` too) is read from the source, so a lazy import that would run back up is caught
too.

Cycles are looked for in the graph of the project's modules (``dgcmjax``, ``render``, ``robot``):
``import a.b`` is an edge to ``a.b``, ``from a import b`` to the module ``a.b`` when there is one
and to ``a`` otherwise. A module is not given edges to the packages above it, which the import
system runs first: a package's ``__init__`` that re-exports its own submodules (``render.objects``,
``robot.baselines``, ``dgcmjax.experience.database``) is then no cycle, and rightly so, since a
submodule that never imports its package cannot see it half initialised. One that does import
its package (``from render.objects import ...`` inside ``render/objects/``) closes a cycle and
is reported, as is every other cycle between two or more modules.
"""

import ast
import tomllib
from pathlib import Path

import pytest
from conftest import REPO

# a package (or module) -> the project packages it must never import. Config files may import
# constants from any package; their loader, which every layer uses, imports none.
FORBIDDEN = {
    "render": {"dgcmjax", "robot"},
    "dgcmjax": {"robot"},
    "configs/loader.py": {"dgcmjax", "render", "robot"},
}

PROJECT = ("dgcmjax", "render", "robot")  # the packages whose module graph is checked
COMMANDS = "dgcmjax.commands"
# dgcmjax's layers, lowest first: a layer -> the layers above it, which it must never import.
# No module outside dgcmjax.commands imports a command (test_no_library_module_imports_a_command).
UPWARD = {
    "dgcmjax.network": ("dgcmjax.training", "dgcmjax.experience", "dgcmjax.viewer", COMMANDS),
    "dgcmjax.training": (COMMANDS,),
    "dgcmjax.experience": (COMMANDS,),
}


def imported_packages(path) -> set[str]:
    """Top-level names of every absolute import in the file at ``path``."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def project_modules(root: Path, packages) -> dict[str, Path]:
    """Dotted name -> file of every module under ``root/<package>`` (a package is its __init__)."""
    modules = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def module_imports(name: str, path: Path, modules) -> set[str]:
    """The project modules (of ``modules``) that the module ``name`` at ``path`` imports."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]

    def known(dotted: str) -> str | None:  # the longest prefix of ``dotted`` that is a module
        while dotted and dotted not in modules:
            dotted = dotted.rpartition(".")[0]
        return dotted or None

    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(known(alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package, one level up per extra dot
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                submodule = f"{base}.{alias.name}"
                found.add(submodule if submodule in modules else known(base))
    return found - {None, name}


def import_graph(root: Path, packages=PROJECT) -> dict[str, set[str]]:
    """Module -> the project modules it imports, for every module of ``packages`` under root."""
    modules = project_modules(root, packages)
    return {name: module_imports(name, path, modules) for name, path in modules.items()}


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of two or more modules (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(cycles)


def within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def upward_imports(graph: dict[str, set[str]]) -> dict[str, list[str]]:
    """Module -> the modules it imports that a rule forbids it (UPWARD, and commands)."""
    wrong = {}
    for module, imports in graph.items():
        above = [
            upper for layer, uppers in UPWARD.items() if within(module, layer) for upper in uppers
        ]
        if not within(module, COMMANDS):
            above.append(COMMANDS)
        bad = sorted(m for m in imports if any(within(m, upper) for upper in above))
        if bad:
            wrong[module] = bad
    return wrong


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_imports_run_one_way(package):
    root = REPO / package
    files = [root] if root.suffix == ".py" else sorted(root.rglob("*.py"))
    assert files, f"no modules found under {package}/"
    wrong = {
        str(f.relative_to(REPO)): sorted(imported_packages(f) & FORBIDDEN[package]) for f in files
    }
    assert {f: names for f, names in wrong.items() if names} == {}


def test_the_reader_sees_lazy_imports(tmp_path):
    module = tmp_path / "m.py"
    module.write_text(
        "def f():\n    from robot.scene import Scene\n    import dgcmjax.commands.train\n"
    )
    assert imported_packages(module) == {"robot", "dgcmjax"}


def test_no_import_cycles_between_modules():
    graph = import_graph(REPO)
    assert len(graph) > 50, "the project's modules were not found"
    cycles = {
        " <-> ".join(cycle): {m: sorted(graph[m] & set(cycle)) for m in cycle}
        for cycle in import_cycles(graph)
    }
    assert cycles == {}


def test_the_cycle_finder_finds_a_planted_cycle(tmp_path):
    package = tmp_path / "pkg"
    package.mkdir()
    # The __init__ re-exports a submodule (no cycle); a imports b by a relative import, b imports
    # a lazily by name, and c only imports a: one cycle, of a and b.
    (package / "__init__.py").write_text("from pkg.a import thing\n")
    (package / "a.py").write_text("from . import b\n\nthing = 1\n")
    (package / "b.py").write_text("import numpy\n\n\ndef f():\n    from pkg.a import thing\n")
    (package / "c.py").write_text("import pkg.a\n")
    graph = import_graph(tmp_path, ("pkg",))
    assert graph == {"pkg": {"pkg.a"}, "pkg.a": {"pkg.b"}, "pkg.b": {"pkg.a"}, "pkg.c": {"pkg.a"}}
    assert import_cycles(graph) == [["pkg.a", "pkg.b"]]
    # a submodule importing its own package closes a cycle through the package's __init__
    (package / "c.py").write_text("from pkg import thing\n")
    (package / "__init__.py").write_text("from pkg.a import thing\nfrom pkg import c\n")
    assert import_cycles(import_graph(tmp_path, ("pkg",))) == [["pkg", "pkg.c"], ["pkg.a", "pkg.b"]]


def test_no_upward_imports_between_dgcmjax_layers():
    assert upward_imports(import_graph(REPO)) == {}


def test_the_layer_check_finds_a_planted_upward_import(tmp_path):
    for module, source in {
        "dgcmjax/__init__.py": "",
        "dgcmjax/network/__init__.py": "",
        "dgcmjax/network/low.py": "def f():\n    from dgcmjax.experience import high\n",
        "dgcmjax/experience/__init__.py": "",
        "dgcmjax/experience/high.py": "from dgcmjax.network import low\n",
        "dgcmjax/experience/user.py": "from dgcmjax.commands import tool\n",
        "dgcmjax/commands/__init__.py": "",
        "dgcmjax/commands/tool.py": "import dgcmjax.experience.high\nimport dgcmjax.commands.other\n",
        "dgcmjax/commands/other.py": "",
        "render/__init__.py": "import dgcmjax.commands\n",
    }.items():
        (tmp_path / module).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / module).write_text(source)
    assert upward_imports(import_graph(tmp_path, ("dgcmjax", "render"))) == {
        "dgcmjax.network.low": ["dgcmjax.experience.high"],
        "dgcmjax.experience.user": ["dgcmjax.commands.tool"],
        "render": ["dgcmjax.commands"],
    }


def test_the_console_scripts_name_functions_that_exist():
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    modules = project_modules(REPO, PROJECT)
    for script, target in scripts.items():
        module, _, function = target.partition(":")
        assert module in modules, f"{script}: no module {module}"
        tree = ast.parse(modules[module].read_text())
        defined = {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
        assert function in defined, f"{script}: {module} defines no {function}()"
