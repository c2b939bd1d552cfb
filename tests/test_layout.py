"""The architecture's one-way imports: ``render`` <- ``dgcmjax`` <- ``robot``.

Every import statement of every module (top-level or inside a function) is read from the source,
so a lazy import that would run back up is caught too.
"""

import ast

import pytest
from conftest import REPO

# a package (or module) -> the project packages it must never import. Config files may import
# constants from any package; their loader, which every layer uses, imports none.
FORBIDDEN = {
    "render": {"dgcmjax", "robot"},
    "dgcmjax": {"robot"},
    "configs/loader.py": {"dgcmjax", "render", "robot"},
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
