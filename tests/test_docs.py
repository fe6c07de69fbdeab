"""The documentation tells the truth about the measured results."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_tables_match_the_results():
    # docs/benchmarks.md's tables and quoted numbers are generated from benchmarks/results/*.json;
    # --check fails when someone reruns a benchmark (or edits the doc) without regenerating.
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "report.py"), "--check"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_readme_picture_and_links_exist():
    readme = (ROOT / "README.md").read_text()
    for target in ("docs/demo.png", "docs/benchmarks.md"):
        assert target in readme and (ROOT / target).exists(), target
