"""The documentation tells the truth about the measured results."""

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_tables_match_the_results():
    # The tables and quoted numbers of README.md and docs/*.md are generated from benchmarks/results/*.json;
    # --check-docs fails when someone reruns a benchmark (or edits a doc) without regenerating. Whether the
    # results themselves are current with the code is tests/test_report.py's check.
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "report.py"), "--check-docs"], capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_readme_picture_and_links_exist():
    readme = (ROOT / "README.md").read_text()
    for target in ("docs/demo.png", "docs/benchmarks.md", "docs/architecture.md"):
        assert target in readme, target
    # every relative link and picture of the README and docs/*.md points at a file that exists
    for doc in (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))):
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text()):
            if "://" not in target:
                assert (doc.parent / target).exists(), f"{doc.relative_to(ROOT)} links to {target}, which does not exist"


#: Runs README blocks one after another in one fresh interpreter, each in a namespace of its own
#: (a block that leans on another's imports or names fails), and names the block that failed.
_RUN_BLOCKS = """
import json, sys, traceback
for k, block in enumerate(json.loads(sys.stdin.read())):
    try:
        exec(compile(block, f"<README block {k + 1}>", "exec"), {"__name__": "__main__"})
    except BaseException:
        traceback.print_exc()
        sys.exit(f"README block {k + 1} failed")
"""


def test_readme_python_examples_run():
    # every ```python block of the README runs as written, from the repository root, in a fresh interpreter
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    assert len(blocks) >= 2
    proc = subprocess.run([sys.executable, "-c", _RUN_BLOCKS], cwd=ROOT, input=json.dumps(blocks), capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
