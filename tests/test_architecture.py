"""docs/architecture.md against the package: the folders it lists, the way imports point, no private name across packages.

The reference is the document itself: its folder table names every package of
``diffshade/``, and its import order (scene -> visibility -> shading and textures -> render
and radiosity -> fit, mitsuba, cli; io after visibility; the root modules
before everything) is checked on every module-level relative import, read with
``ast`` (nothing is imported). Function-local imports are exempt from the
order: the document allows them for a real cycle (``render(method=
"radiosity")``) and for optional or costly dependencies.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "diffshade"
ARCHITECTURE = ROOT / "docs" / "architecture.md"

#: Position of each package in the import order of docs/architecture.md; "" is the root
#: modules (_numerics, _lambert, _validate, _xla, color). A module may import, at module
#: level, only packages whose rank is at most its own.
RANK = {"": 0, "scene": 1, "visibility": 2, "shading": 3, "io": 3, "textures": 3, "render": 4, "radiosity": 4, "raytrace": 4, "fit": 5, "mitsuba": 5, "cli": 6}


def _packages() -> set:
    return {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}


def _relative_imports():
    """``(file, line, own package, target package, target path, names, at module level)`` of every relative import."""
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).parts
        own = rel[0] if len(rel) > 1 else ""
        tree = ast.parse(path.read_text(encoding="utf-8"))
        top = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            if not (isinstance(node, ast.ImportFrom) and node.level):
                continue
            folders = list(rel[:-1])
            base = folders[: len(folders) - (node.level - 1)]
            target = base + [m for m in (node.module or "").split(".") if m]
            package = target[0] if target and target[0] in RANK else ""
            yield path.relative_to(ROOT), node.lineno, own, package, target, [a.name for a in node.names], id(node) in top


def test_the_folder_table_lists_every_package_and_nothing_else():
    listed = set(re.findall(r"^\| `(\w+)/` \|", ARCHITECTURE.read_text(encoding="utf-8"), flags=re.M))
    assert listed == _packages()
    assert set(RANK) - {""} == _packages()  # this test's order knows every package too


def test_module_level_imports_point_one_way():
    wrong = [
        f"{f}:{line}: {own or 'root'} imports {package}"
        for f, line, own, package, _, _, top in _relative_imports()
        # the root __init__ is the public facade: it re-exports from every package
        if top and f != Path("diffshade/__init__.py") and RANK[package] > RANK[own]
    ]
    assert not wrong, "\n".join(wrong)


def test_no_private_name_crosses_a_package():
    wrong = []
    for f, line, own, package, target, names, _ in _relative_imports():
        if package == own or not package:
            continue  # inside one package, or a root module (_validate, _numerics, ...) shared by all
        private_module = [m for m in target[1:] if m.startswith("_")]
        private_names = [n for n in names if n.startswith("_") and not n.startswith("__")]
        if private_module or private_names:
            wrong.append(f"{f}:{line}: {'.'.join(target)} {private_names}")
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("name", sorted(RANK.keys() - {""}))
def test_each_package_says_what_it_is_for(name):
    doc = ast.get_docstring(ast.parse((PACKAGE / name / "__init__.py").read_text(encoding="utf-8")))
    assert doc and len(doc.split()) >= 5, name


def test_every_test_file_is_ranked_for_the_workers():
    """``conftest.LONGEST_FIRST`` names every test file once: an unranked file would run last, however long it is."""
    from conftest import LONGEST_FIRST

    files = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "tests").glob("test_*.py"))
    assert sorted(LONGEST_FIRST) == files, (
        f"rank these in tests/conftest.py LONGEST_FIRST by their time in make test's file table: "
        f"missing {sorted(set(files) - set(LONGEST_FIRST))}, not a test file {sorted(set(LONGEST_FIRST) - set(files))}")
