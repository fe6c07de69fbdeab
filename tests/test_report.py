"""benchmarks/report.py --check: a result whose measured sources changed since its run is stale, and says so.

The provenance record (commit, measured sources, a SHA-256 of each file's
contents) is written by ``benchmarks/common.write_json``; these tests build the
same records in a temporary copy of the checkout with ``report.provenance``
(standard library only, so no benchmark has to run), then edit the copy.
"""

import ast
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import module_from_path

ROOT = Path(__file__).resolve().parents[1]
REPORT = ROOT / "benchmarks" / "report.py"


report = module_from_path(REPORT, "report")
common = module_from_path(ROOT / "benchmarks" / "common.py", "_bench_common", ROOT / "benchmarks")

# What a shading figure and a rasterizer figure measure, as the scripts declare them.
GEOMETRY = list(common.GEOMETRY_STAGE)
SHADING = list(common.RENDER_PIPELINE)


def check(root, *args):
    return subprocess.run([sys.executable, str(REPORT), "--check", "--root", str(root), *args],
                          capture_output=True, text=True)


@pytest.fixture
def checkout(tmp_path):
    """A copy of the sources, results and docs in which every result is current (fresh provenance)."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".*")
    for folder in ("diffshade", "benchmarks", "docs"):
        shutil.copytree(ROOT / folder, tmp_path / folder, ignore=ignore)
    shutil.copy(ROOT / "README.md", tmp_path / "README.md")
    results = tmp_path / "benchmarks" / "results"
    for path in report.result_files(results):
        data = json.loads(path.read_text())
        measures = SHADING if path.stem in ("perf_shading", "shading_accuracy") else GEOMETRY
        fresh = report.provenance(tmp_path, tmp_path / "benchmarks" / f"{path.stem}.py", measures)
        # the copy is not a git checkout: the run's commit and times stay as recorded (the docs show them)
        data["provenance"] = {**fresh, **{k: v for k, v in data.get("provenance", {}).items()
                                          if k not in ("script", "measures", "sources")}}
        path.write_text(json.dumps(data, indent=2) + "\n")
    return tmp_path


def _stale_names(stderr):
    return {line.split(":")[0].strip() for line in stderr.splitlines() if line.startswith("  benchmarks/results/")}


def test_provenance_hashes_the_contents_of_every_measured_file(checkout):
    record = report.provenance(checkout, checkout / "benchmarks" / "perf_shading.py", SHADING)
    assert "benchmarks/perf_shading.py" in record["sources"] and "benchmarks/common.py" in record["sources"]
    illum = "diffshade/shading/illumination.py"
    assert record["sources"][illum] == hashlib.sha256((checkout / illum).read_bytes()).hexdigest()[:16]
    assert not any("__pycache__" in f or f.endswith(".pyc") for f in record["sources"])
    assert "diffshade/fit/__init__.py" not in record["sources"]  # not declared, not hashed
    with pytest.raises(ValueError, match="does not exist"):
        report.provenance(checkout, checkout / "benchmarks" / "perf_shading.py", ["diffshade/no_such_package"])


def test_check_fails_when_a_measured_source_changes(checkout):
    proc = check(checkout)
    assert proc.returncode == 0, proc.stdout + proc.stderr

    # an edit outside what any result measures leaves them all current
    fit_init = checkout / "diffshade" / "fit" / "__init__.py"
    fit_init.write_text(fit_init.read_text() + "# an unrelated edit\n")
    assert check(checkout).returncode == 0

    illum = checkout / "diffshade" / "shading" / "illumination.py"
    illum.write_text(illum.read_text() + "\n# an edit to the shading stage\n")
    (checkout / "diffshade" / "visibility" / "_new_kernel.py").write_text('"""A new module in a measured folder."""\n')
    proc = check(checkout)
    assert proc.returncode == 1
    results = checkout / "benchmarks" / "results"
    all_stale = {f"benchmarks/results/{p.name}" for p in report.result_files(results)}
    shading = {f"benchmarks/results/{n}.json" for n in ("perf_shading", "shading_accuracy")} & all_stale
    assert shading, "the copy has no shading result to go stale"
    assert _stale_names(proc.stderr) == all_stale, proc.stderr  # every result measures the geometry stage
    for line in proc.stderr.splitlines():
        name = line.split(":")[0].strip()
        if name in shading:
            assert "changed diffshade/shading/illumination.py" in line, line
        if name in all_stale:
            assert "added diffshade/visibility/_new_kernel.py" in line and "rerun benchmarks/" in line, line


def test_check_fails_on_a_result_without_provenance(checkout):
    path = checkout / "benchmarks" / "results" / "raster_speed.json"
    data = json.loads(path.read_text())
    del data["provenance"]
    path.write_text(json.dumps(data))
    proc = check(checkout)
    assert proc.returncode == 1
    assert _stale_names(proc.stderr) == {"benchmarks/results/raster_speed.json"}, proc.stderr
    assert "no provenance record" in proc.stderr and "rerun benchmarks/raster_speed.py" in proc.stderr


def test_check_fails_when_a_doc_is_out_of_date(checkout):
    doc = checkout / "docs" / "benchmarks.md"
    text = doc.read_text()
    start = text.index("<!-- value:")
    end = text.index("<!-- /value -->", start)
    opening = text.index("-->", start) + 3
    doc.write_text(text[:opening] + "999" + text[end:])
    proc = check(checkout)
    assert proc.returncode == 1 and "docs/benchmarks.md" in proc.stderr and "+" in proc.stdout


def test_every_result_is_current_and_every_doc_up_to_date():
    # Fails, listing each stale JSON and its changed files, until the benchmarks named are rerun.
    proc = subprocess.run([sys.executable, str(REPORT), "--check"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr + proc.stdout[-4000:]


def _root_modules_imported(folder: Path) -> set[str]:
    """The ``diffshade/<name>.py`` root modules that the files under ``folder`` import (relative imports, by AST)."""
    out = set()
    for path in folder.rglob("*.py"):
        depth = len(path.relative_to(ROOT / "diffshade").parts) - 1  # 0 for a root module
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == depth + 1 and node.module:
                root_file = ROOT / "diffshade" / f"{node.module.split('.')[0]}.py"
                if root_file.is_file():
                    out.add(root_file.relative_to(ROOT).as_posix())
    return out


def test_the_stage_lists_cover_their_imports():
    """Every root module that a measured stage's packages import is measured with them.

    A figure of the shading stage depends on Lambert's contour (``_lambert.py``) and the
    mesh checks (``_validate.py``) as much as on ``shading/``: an edit to either must make
    it stale.
    """
    for stage in (GEOMETRY, SHADING):
        measured = set(report.source_files(ROOT, stage))
        for folder in (ROOT / name for name in stage if (ROOT / name).is_dir()):
            missing = _root_modules_imported(folder) - measured
            assert not missing, f"{folder.relative_to(ROOT)} imports {sorted(missing)}, which {stage} does not measure"
