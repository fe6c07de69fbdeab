#!/usr/bin/env python
"""Regenerate the figures of the README and docs/*.md from the benchmark results, and check that the results are current.

Two checks, so that no figure in the docs can go stale:

1. **Results against the code.** Every ``benchmarks/results/*.json`` carries a
   ``provenance`` record, written by ``common.write_json``: the commit it ran at,
   the sources it measures (the ``diffshade/`` packages and files its script
   declares in ``MEASURES``, the script itself and ``common.py``), and a SHA-256
   of each of those files' contents. Contents, not the commit or mtimes: an
   unrelated commit leaves a result current, an edit to a measured file makes it
   stale. ``--check`` names each stale JSON and the files that changed.
2. **Docs against the results.** In ``README.md`` and every ``docs/*.md``,
   everything between marker comments is regenerated:

       <!-- table:NAME -->
       ...generated markdown table...
       <!-- /table -->

   and, inline in the prose, single numbers:

       ... runs in <!-- value:NAME -->128<!-- /value --> ms ...

The narrative around the markers stays hand-written; it should speak of what the
tables show (ratios, trends), and take any number it quotes from a ``value``
marker. ``TABLES`` and ``VALUES`` below list the names; a marker with an unknown
name is an error.

    python benchmarks/report.py                # rewrite the markers of README.md and docs/*.md in place
    python benchmarks/report.py --check        # exit 1 if a result is stale or a doc out of date (with a diff)
    python benchmarks/report.py --check-docs   # only the second check (the docs match the JSON as it is)

Standard library only (no JAX), so ``--check`` is cheap enough for a test; that is
also why the source hashing lives here and ``common.py`` imports it.
"""

from __future__ import annotations

import argparse
import difflib
import hashlib
import json
import re
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"

FILES = {
    "acc": "shading_accuracy.json",
    "perf": "perf_shading.json",
    "raster": "raster_speed.json",
    "spp": "mitsuba_spp.json",
    "backend": "backend_speed.json",
    "fvm": "fit_vs_mitsuba.json",
    "facc": "fit_accuracy.json",
    "rad": "radiosity.json",
    "agree": "mitsuba_agreement.json",
    "cold": "cold_start.json",
    "film": "film.json",
    "rtol": "accuracy_on_request.json",
    "default": "default_render.json",
    "rt": "raytrace.json",
    "tex": "textures.json",
}


def default_docs(root: Path = ROOT) -> list[Path]:
    """Every document whose markers report.py regenerates (a document may have none)."""
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


# ----------------------------------------------------------------------------------
# Provenance: which sources a result measures, and whether they changed since its run
# ----------------------------------------------------------------------------------

# Always measured: the timing and JSON helpers every script uses.
COMMON_SOURCES = ("benchmarks/common.py",)


def _skipped(path: Path) -> bool:
    """Byte code and hidden files are not sources (they come and go without an edit)."""
    return path.suffix == ".pyc" or any(part == "__pycache__" or part.startswith(".") for part in path.parts)


def source_files(root: Path, measures) -> list[str]:
    """The files that ``measures`` (paths relative to ``root``, files or folders) name, sorted, relative.

    A folder stands for every file below it. A named path that does not exist is an
    error: a declaration that measures nothing would make a result look current forever.
    """
    out = set()
    for name in measures:
        path = root / name
        if path.is_file():
            out.add(Path(name).as_posix())
        elif path.is_dir():
            out.update(f.relative_to(root).as_posix() for f in path.rglob("*")
                       if f.is_file() and not _skipped(f.relative_to(root)))
        else:
            raise ValueError(f"measured source {name!r} does not exist under {root}")
    return sorted(out)


def file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def source_hashes(root: Path, measures) -> dict[str, str]:
    """``{relative path: SHA-256 prefix of its contents}`` for every file that ``measures`` names."""
    return {name: file_digest(root / name) for name in source_files(root, measures)}


def _git(root: Path, *args) -> str | None:
    try:
        proc = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return proc.stdout


def provenance(root: Path, script, measures, common=COMMON_SOURCES) -> dict:
    """The ``provenance`` record of a result: commit, measured sources and their content hashes.

    ``script`` is the benchmark's own file and ``measures`` what it declares; both,
    with ``common`` (a benchmark's: ``COMMON_SOURCES``; a notebook's: its builders'
    harness, ``notebooks/_nbbuild.py``), are hashed. ``uncommitted`` lists the
    measured files that differ from the commit (the hashes, not the commit, are
    what ``--check`` and the notebooks' test compare).
    """
    script = Path(script).resolve().relative_to(root.resolve()).as_posix()
    declared = sorted({script, *common, *(Path(m).as_posix() for m in measures)})
    hashes = source_hashes(root, declared)
    status = _git(root, "status", "--porcelain", "--untracked-files=all", "--", *declared)
    commit = _git(root, "rev-parse", "HEAD")
    return {
        "commit": commit.strip() if commit else None,
        "uncommitted": sorted(line[3:] for line in status.splitlines() if line.strip()) if status else [],
        "script": script,
        "measures": declared,
        "sources": hashes,
    }


def stale_sources(root: Path, record: dict) -> list[str]:
    """What changed in a result's measured sources since its run: ``["changed X", "added Y", ...]``."""
    old = record["sources"]
    try:
        new = source_hashes(root, record["measures"])
    except ValueError as e:  # a measured folder or file was removed or moved
        return [f"missing {m}" for m in record["measures"] if not (root / m).exists()] or [str(e)]
    out = [f"changed {f}" for f in sorted(old) if f in new and new[f] != old[f]]
    out += [f"removed {f}" for f in sorted(set(old) - set(new))]
    out += [f"added {f}" for f in sorted(set(new) - set(old))]
    return out


def result_files(results_dir: Path) -> list[Path]:
    """The results that must be current: every JSON in ``results_dir`` but ``--quick`` runs' ``*_quick.json``."""
    return sorted(p for p in results_dir.glob("*.json") if not p.stem.endswith("_quick"))


def stale_results(root: Path, results_dir: Path) -> dict[str, str]:
    """``{JSON path: why it is stale}`` for every result without provenance or with changed sources.

    A result of ``FILES`` whose script exists but that has never been written is
    listed too: the docs cannot quote a benchmark nobody ran.
    """
    out = {}
    for name in FILES.values():
        script = root / "benchmarks" / f"{Path(name).stem}.py"
        if script.exists() and not (results_dir / name).exists():
            out[_label(results_dir / name, root)] = f"missing: run benchmarks/{script.name}"
    for path in result_files(results_dir):
        label = _label(path, root)
        try:
            record = json.loads(path.read_text()).get("provenance")
        except json.JSONDecodeError as e:
            out[label] = f"not valid JSON ({e})"
            continue
        script = f"benchmarks/{path.stem}.py"
        if not isinstance(record, dict) or not {"commit", "measures", "sources"} <= set(record):
            out[label] = f"no provenance record (commit and source hashes): rerun {script}"
            continue
        changes = stale_sources(root, record)
        if changes:
            commit = (record["commit"] or "unknown commit")[:10]
            out[label] = f"measured sources changed since its run at {commit}: {', '.join(changes)}; rerun {record.get('script', script)}"
    return out


TABLE_RE = re.compile(r"(<!-- table:(?P<name>[A-Za-z][\w.-]*) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)
VALUE_RE = re.compile(r"(<!-- value:(?P<name>[A-Za-z][\w.-]*) -->)(?P<body>[^\n]*?)(<!-- /value -->)")
OPEN_TABLE_RE = re.compile(r"<!-- table:[A-Za-z][\w.-]* -->")
OPEN_VALUE_RE = re.compile(r"<!-- value:[A-Za-z][\w.-]* -->")


# ----------------------------------------------------------------------------------
# Formatting
# ----------------------------------------------------------------------------------


def ms(x):
    """A time in ms: 2 decimals below 100 ms, 1 above."""
    return "–" if x is None else (f"{x:.2f}" if x < 100 else f"{x:.1f}")


def sec(x):
    return "–" if x is None else f"{x:.2f}"


def sci(x, digits=2):
    """``1.23e-04`` style (``0`` for an exact zero)."""
    if x is None:
        return "–"
    return "0" if x == 0 else f"{x:.{digits}e}"


def short(x):
    """``3.6e-5`` style, for small differences."""
    if x is None:
        return "–"
    if x == 0:
        return "0"
    m, e = f"{x:.1e}".split("e")
    return f"{m}e{int(e)}"


def ratio(x, digits=2):
    return "–" if x is None else f"{x:.{digits}f}"


def table(header, rows, align=None):
    """A markdown table; ``align`` is one of 'l'/'r' per column (default: first left, rest right)."""
    align = align or ("l" + "r" * (len(header) - 1))
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" if a == "l" else "---:" for a in align) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def slashed(values, fmt):
    return " / ".join(fmt(v) for v in values)


def goal_text(r, goal, met):
    return f"**{r:.2f}, {'met' if met else 'not met'}**"


# ----------------------------------------------------------------------------------
# shading_accuracy.json
# ----------------------------------------------------------------------------------


def _exponents(acc):
    return [float(n) for n in acc["config"]["exponents"]]


def _default_level(acc):
    return acc["default_sphere_level"]["DEFAULT_SPHERE_LEVEL"]


def _tess(acc, family=None, shading=None, n=None, knob=None):
    return [
        r
        for r in acc["tessellation"]
        if (family is None or r["family"] == family)
        and (shading is None or r["shading"] == shading)
        and (n is None or r["n"] == n)
        and (knob is None or r["knob"] == knob)
    ]


def _meshes(acc, families=("icosphere", "uv_sphere")):
    """(label, family, knob, shading) -> {n: row}, in the JSON's order."""
    out = {}
    for r in acc["tessellation"]:
        if r["family"] in families:
            out.setdefault((r["label"], r["family"], _knob(r["knob"]), r["shading"]), {})[r["n"]] = r
    return out


def _knob(k):
    return tuple(k) if isinstance(k, list) else k


def t_tessellation(R):
    acc = R["acc"]
    exps = _exponents(acc)
    default = _default_level(acc)
    rows = []
    for (label, family, knob, shading), by_n in _meshes(acc).items():
        r = next(iter(by_n.values()))
        is_default = family == "icosphere" and knob == default
        bold = is_default and shading == "phong"
        err = [sci(by_n[n]["rel_rmse"]) for n in exps]
        if bold:
            err = [f"**{e}**" for e in err]
        mid = by_n.get(50.0, r)
        rows.append(
            [
                f"**{label}**" if is_default else label,
                r["faces"],
                f"{r['h_mean_edge']:.4f}",
                f"**{shading}**" if bold else shading,
                *err,
                sci(mid["max_abs_error"]),
                ms(r["ms_per_frame_float32"]),
                ms(r["ms_per_frame_float64"]),
                sec(r["prepare_s"]),
            ]
        )
    header = ["mesh", "faces", "h (mean edge)", "shading"]
    header += [f"rel RMSE n={int(exps[0])}"] + [f"n={int(n)}" for n in exps[1:]]
    header += ["max abs n=50", "ms f32", "ms f64", "prepare s"]
    return table(header, rows, "lrrl" + "r" * (len(header) - 4))


def t_shading_cost(R):
    """Per shading algorithm: the range of its float32 time over the meshes, and where the extremes are."""
    acc = R["acc"]
    rows = []
    per = {"flat": "face", "gouraud": "vertex (then 3 colour images interpolated per pixel)", "phong": "pixel"}
    meshes = _meshes(acc)
    for shading in ("flat", "gouraud", "phong"):
        sel = [next(iter(v.values())) for (_, _, _, sh), v in meshes.items() if sh == shading]
        if not sel:
            continue
        lo = min(sel, key=lambda r: r["ms_per_frame_float32"])
        hi = max(sel, key=lambda r: r["ms_per_frame_float32"])
        rows.append(
            [
                shading,
                per[shading],
                f"{ms(lo['ms_per_frame_float32'])} ({lo['label']})",
                f"{ms(hi['ms_per_frame_float32'])} ({hi['label']})",
            ]
        )
    return table(["shading", "model evaluated once per", "fastest, ms f32", "slowest, ms f32"], rows, "llrr")


def t_phong_vs_gouraud(R):
    """Per mesh: Gouraud's error over Phong's at each n, and Phong's time over Gouraud's."""
    acc = R["acc"]
    exps = _exponents(acc)
    meshes = _meshes(acc)
    rows = []
    for (label, family, knob, shading), by_n in meshes.items():
        if shading != "phong":
            continue
        g = meshes.get((label, family, knob, "gouraud"))
        if not g:
            continue
        p0, g0 = next(iter(by_n.values())), next(iter(g.values()))
        rows.append(
            [
                label,
                p0["faces"],
                slashed([g[n]["rel_rmse"] / by_n[n]["rel_rmse"] for n in exps], lambda x: f"{x:.1f}"),
                ratio(p0["ms_per_frame_float32"] / g0["ms_per_frame_float32"]),
            ]
        )
    ns = " / ".join(str(int(n)) for n in exps)
    return table(["mesh", "faces", f"Gouraud rel RMSE / Phong's, n = {ns}", "Phong ms / Gouraud ms (f32)"], rows)


def _phong_gouraud_ratios(R):
    acc = R["acc"]
    exps = _exponents(acc)
    meshes = _meshes(acc)
    err, time = [], []
    for (label, family, knob, shading), by_n in meshes.items():
        g = meshes.get((label, family, knob, "gouraud"))
        if shading != "phong" or not g:
            continue
        err += [g[n]["rel_rmse"] / by_n[n]["rel_rmse"] for n in exps]
        time.append(next(iter(by_n.values()))["ms_per_frame_float32"] / next(iter(g.values()))["ms_per_frame_float32"])
    return err, time


def t_analytic(R):
    acc = R["acc"]
    exps = _exponents(acc)
    rows = []
    order = {"phong": 0, "gouraud": 1}
    items = _meshes(acc, families=("icosphere_analytic",))
    # Levels 3+ for Phong, the two finest for Gouraud: enough to show the slope and the level-5 gain.
    levels = sorted({k for (_, _, k, _) in items})
    keep = {"phong": levels[2:] if len(levels) > 3 else levels, "gouraud": levels[-2:]}
    for (label, _family, knob, shading), by_n in sorted(items.items(), key=lambda kv: (order[kv[0][3]], kv[0][2])):
        if knob not in keep[shading]:
            continue
        r = next(iter(by_n.values()))
        rows.append([label, r["faces"], shading, *[sci(by_n[n]["rel_rmse"]) for n in exps], sci(by_n[50.0]["max_abs_error"])])
    header = ["mesh", "faces", "shading", f"rel RMSE n={int(exps[0])}"] + [f"n={int(n)}" for n in exps[1:]] + ["max abs n=50"]
    return table(header, rows, "lrl" + "r" * (len(header) - 3))


def t_convergence(R):
    acc = R["acc"]
    groups = {}
    for c in acc["convergence"]:
        groups.setdefault((c["family"], c["shading"]), []).append(c)
    rows = []
    for (family, shading), cs in groups.items():
        cs = sorted(cs, key=lambda c: c["n"])
        f = lambda x: "–" if x is None else f"{x:.2f}"  # noqa: E731
        rows.append(
            [
                family,
                shading,
                " / ".join(str(int(c["n"])) for c in cs),
                " / ".join(f(c["slope_rel_rmse_all"]) for c in cs),
                " / ".join(f(c["slope_rel_rmse_finest3"]) for c in cs),
                " / ".join(f(c["slope_max_abs_all"]) for c in cs),
            ]
        )
    return table(
        ["mesh family", "shading", "n", "slope (all)", "slope (finest 3)", "slope of max abs (all)"], rows, "llrrrr"
    )


def t_default_level(R):
    acc = R["acc"]
    tol = acc["config"]["tolerance_rel_rmse"]
    default = _default_level(acc)
    below = acc["smallest_icosphere_level_below_tolerance"]
    below_exact = acc.get("smallest_icosphere_level_below_tolerance_analytic_normals", {})
    rows = []
    for n in _exponents(acc):
        key = f"phong/n={int(n)}"
        e4 = _tess(acc, "icosphere", "phong", n, default - 1)
        e5 = _tess(acc, "icosphere", "phong", n, default)
        x4 = _tess(acc, "icosphere_analytic", "phong", n, default - 1)
        e4 = e4[0]["rel_rmse"] if e4 else None
        e5 = e5[0]["rel_rmse"] if e5 else None
        x4 = x4[0]["rel_rmse"] if x4 else None
        rows.append(
            [
                int(n),
                sci(e4),
                ratio(e4 / tol, 1) if e4 else "–",
                sci(e5),
                ratio(tol / e5, 1) if e5 else "–",
                sci(x4),
                f"**{below.get(key)}**" if below.get(key) is not None else "none tried",
                below_exact.get(key, "–") if below_exact.get(key) is not None else "none tried",
            ]
        )
    L = default
    header = [
        "n",
        f"level {L - 1}",
        f"level {L - 1}: error / goal",
        f"level {L}",
        f"level {L}: goal / error",
        f"level {L - 1}, exact normals",
        "smallest level < 0.1%",
        "same, exact normals",
    ]
    return table(header, rows, "r" * len(header))


def t_default_level_cost(R):
    acc = R["acc"]
    default = _default_level(acc)
    rows = []
    for level in (default - 1, default, default + 1):
        sel = _tess(acc, "icosphere", "phong", knob=level)
        if sel:
            r = sel[0]
            rows.append([level, r["faces"], ms(r["ms_per_frame_float32"]), ms(r["ms_per_frame_float64"]), sec(r["prepare_s"])])
    return table(["icosphere level", "faces", "phong ms f32", "phong ms f64", "prepare s"], rows)


def _effects(R):
    return R["acc"]["effects"]["rows"]


def t_effects(R):
    rows_in = _effects(R)
    base = rows_in[0]["ms_per_frame_float32"]
    base64 = rows_in[0]["ms_per_frame_float64"]
    rows = []
    for k, r in enumerate(rows_in):
        lights = ", ".join(name.removesuffix("Light").lower() for name in r["lights"])
        f32 = ms(r["ms_per_frame_float32"])
        rows.append(
            [
                r["case"],
                ", ".join(r["effects"]),
                lights,
                f"**{f32}**" if k == 0 else f32,
                ratio(r["ms_per_frame_float32"] / base, 1),
                ms(r["ms_per_frame_float64"]),
                ratio(r["ms_per_frame_float64"] / base64, 1),
                "yes" if r["jaxpr_has_pow"] else "no",
                r.get("jaxpr_lines", "–"),
            ]
        )
    header = ["case", "effects compiled", "lights", "ms/frame f32", "/ row 1", "ms/frame f64", "/ row 1"]
    header += ["`pow` in jaxpr", "jaxpr lines"]
    return table(header, rows, "lll" + "rrrr" + "lr")


def _supersampling(R):
    return R["acc"]["supersampling"]["rows"]


def t_supersampling(R):
    ss = _supersampling(R)
    t1 = ss[0]["ms_per_frame_float32"]
    t1_64 = ss[0]["ms_per_frame_float64"]
    rows = [
        [
            r["s"],
            r["samples_per_pixel"],
            sci(r["rel_rmse_vs_exact_s8"]),
            f"{r['max_abs_vs_exact_s8']:.3f}",
            sci(r["exact_s_rel_rmse_vs_exact_s8"]),
            sci(r["mesh_vs_exact_same_s_rel_rmse"]),
            ms(r["ms_per_frame_float32"]),
            ratio(r["ms_per_frame_float32"] / t1, 1),
            ratio(r["ms_per_frame_float32"] / t1 / r["samples_per_pixel"]),
            ms(r["ms_per_frame_float64"]),
            ratio(r["ms_per_frame_float64"] / t1_64 / r["samples_per_pixel"]),
            sec(r["prepare_s"]),
        ]
        for r in ss
    ]
    ref = R["acc"]["supersampling"]["reference_s"]
    header = [
        "s",
        "samples/pixel",
        f"rel RMSE vs exact s={ref}",
        "max abs",
        f"exact at s vs exact s={ref}",
        "mesh vs exact, same s",
        "ms/frame f32",
        "f32 time / s=1",
        "f32 time per sample / s=1",
        "ms/frame f64",
        "f64 time per sample / s=1",
        "prepare s",
    ]
    return table(header, rows, "r" * len(header))


def t_float32_64(R):
    acc = R["acc"]
    fp = acc["float32_vs_float64"]["rows"]
    groups = {}
    for r in fp:
        groups.setdefault(r["shading"], []).append(r)
    rows = []
    for shading, rs in groups.items():
        rs = sorted(rs, key=lambda r: r["n"])
        r0 = rs[0]
        rows.append(
            [
                shading,
                " / ".join(str(int(r["n"])) for r in rs),
                ms(r0["ms_per_frame_float32"]),
                ms(r0["ms_per_frame_float64"]),
                ratio(r0["speedup_f32"]),
                slashed([r["max_rel_diff_f32_vs_f64"] for r in rs], short),
                slashed([r["rel_rmse_float32"] for r in rs], lambda x: sci(x, 3)),
                slashed([r["rel_rmse_float64"] for r in rs], lambda x: sci(x, 3)),
                slashed([abs(r["rel_rmse_float32"] - r["rel_rmse_float64"]) / r["rel_rmse_float64"] for r in rs], short),
            ]
        )
    header = [
        "shading",
        "n",
        "ms f32",
        "ms f64",
        "f64 / f32",
        "max rel diff f32 vs f64 (interior)",
        "rel RMSE vs exact, f32",
        "f64",
        "\\|f32 − f64\\| / f64 of the rel RMSE",
    ]
    return table(header, rows, "l" + "r" * (len(header) - 1))


def _float_summary(acc):
    rows = acc["tessellation"]
    # One time per (mesh, shading): the rows for the three n share it.
    timed = {(r["label"], r["shading"]): r for r in rows}.values()
    speed = [r["ms_per_frame_float64"] / r["ms_per_frame_float32"] for r in timed]
    worst_diff = max(rows, key=lambda r: r["max_rel_diff_f32_vs_f64"])
    rmse_gap = lambda r: abs(r["rel_rmse_float32"] - r["rel_rmse"]) / r["rel_rmse"]  # noqa: E731
    worst_gap = max(rows, key=rmse_gap)
    finest = max(r["knob"] for r in rows if r["family"] == "icosphere")
    fine = [r for r in rows if r["family"] == "icosphere" and r["knob"] == finest]
    worst_fine = max(fine, key=lambda r: r["max_rel_diff_f32_vs_f64"])
    return {
        "speed": speed,
        "worst_diff": worst_diff,
        "worst_gap": worst_gap,
        "gap": rmse_gap(worst_gap),
        "finest": finest,
        "worst_fine": worst_fine,
    }


def t_float_summary(R):
    s = _float_summary(R["acc"])
    where = lambda r: f"{r['label']}, {r['shading']}, n = {int(r['n'])}"  # noqa: E731
    wf = s["worst_fine"]
    rows = [
        [
            "f64 / f32 shading time, over every mesh and shading",
            f"{min(s['speed']):.2f} to {max(s['speed']):.2f} (median {statistics.median(s['speed']):.2f})",
            "",
        ],
        ["largest max rel diff f32 vs f64 (interior)", short(s["worst_diff"]["max_rel_diff_f32_vs_f64"]), where(s["worst_diff"])],
        ["largest \\|f32 − f64\\| / f64 of the rel RMSE vs exact", short(s["gap"]), where(s["worst_gap"])],
        [
            f"icosphere level {s['finest']}: largest max rel diff f32 vs f64, against that case's rel RMSE",
            f"{short(wf['max_rel_diff_f32_vs_f64'])} against {sci(wf['rel_rmse'])}",
            where(wf),
        ],
    ]
    return table(["over the whole tessellation sweep", "value", "where"], rows, "lrl")


# ----------------------------------------------------------------------------------
# perf_shading.json
# ----------------------------------------------------------------------------------


def _runs(R):
    runs = R["perf"]["runs"]
    return [runs[k] for k in ("float32", "float64") if k in runs]


def t_perf_agreement(R):
    rows = []
    for run in _runs(R):
        a = run["agreement"]
        for name in ("bare", "bare_sum_axis", "bare_exp_log_pow"):
            if name in a:
                rows.append(
                    [
                        run["dtype"],
                        f"`{name}`",
                        f"{a['peak']:.2f}",
                        short(a[name]["max_abs_diff"]),
                        short(a[name]["max_abs_diff_rel_to_peak"]),
                        short(a["tolerance_rel_to_peak"]),
                        "yes" if a[name]["agrees"] else "**no**",
                    ]
                )
    header = ["dtype", "variant", "image peak", "max abs diff vs diffshade", "relative to peak", "tolerance", "agrees"]
    return table(header, rows, "ll" + "r" * 4 + "l")


def t_perf_shading(R):
    rows = []
    for run in _runs(R):
        s = run["shading"]
        label = run["dtype"] + (" (default)" if run["dtype"] == "float32" else "")
        rows.append(
            [
                label,
                ms(s["diffshade_ms"]),
                ms(s["diffshade_inside_jit_ms"]),
                ms(s["bare_ms"]),
                goal_text(s["ratio"], s["goal"], s["meets_goal"]),
                ratio(s["ratio_min"]),
                ratio(s["diffshade_inside_jit_ms"] / s["bare_ms"]),
                ms(s["bare_sum_axis_ms"]),
                ratio(s["ratio_vs_bare_sum_axis"]),
                ms(s["bare_exp_log_pow_ms"]),
            ]
        )
    goal = _runs(R)[0]["shading"]["goal"]
    header = [
        "dtype",
        "diffshade ms",
        "inside `filter_jit` ms",
        "bare ms",
        f"**ratio (goal ≤ {goal:g})**",
        "ratio of minima",
        "inside `filter_jit` / bare",
        "bare_sum_axis ms",
        "diffshade / bare_sum_axis",
        "bare_exp_log_pow ms",
    ]
    return table(header, rows)


def t_jacobian(R):
    rows = []
    for run in _runs(R):
        j = run["jacobian"]
        fd = j["finite_difference_rel_error"]
        rows.append(
            [
                run["dtype"],
                ms(j["forward_ms"]),
                ms(j["forward_and_jacobian_ms"]),
                goal_text(j["ratio"], j["goal"], j["meets_goal"]),
                ratio(j["ratio_min"]),
                short(fd.get("kd_r")),
                short(fd.get("n")),
            ]
        )
    goal = _runs(R)[0]["jacobian"]["goal"]
    n_params = 8
    header = [
        "dtype",
        "forward ms",
        f"forward + Jacobian ({n_params} params) ms",
        f"**ratio (goal ≤ {goal:g})**",
        "ratio of minima",
        "FD rel error, k_d red",
        "FD rel error, n",
    ]
    return table(header, rows)


OP_LABELS = {
    "multiply_add": "`x * 1.5 + 0.5`",
    "sqrt": "`sqrt`",
    "power(x, n)": "`power(x, 40)`",
    "exp(n log x)": "`exp(40 log x)`",
    "arccos": "`arccos`",
    "cos": "`cos`",
    "dot3 as sum(a * b, axis=-1)": "3-vector dot as `sum(a * b, axis=-1)`",
    "dot3 as vmap(jnp.dot)": "3-vector dot as `vmap(jnp.dot)`",
    "dot3 as x x + y y + z z": "3-vector dot as `x x' + y y' + z z'` (`dot3`)",
}


def t_single_ops(R):
    runs = _runs(R)
    keys = list(runs[0]["elementwise_ms"])
    rows = [[OP_LABELS.get(k, f"`{k}`"), *[ms(run["elementwise_ms"].get(k)) for run in runs]] for k in keys]
    return table(["op", *[f"{run['dtype']} ms" for run in runs]], rows)


# ----------------------------------------------------------------------------------
# raster_speed.json
# ----------------------------------------------------------------------------------


def _raster(R):
    """(width, height, faces) -> {dtype: row}."""
    out = {}
    for r in R["raster"]["results"]:
        out.setdefault((r["width"], r["height"], r["faces"]), {})[r["dtype"]] = r
    return out


def t_raster(R):
    rows = []
    for (w, h, faces), by in _raster(R).items():
        f32, f64 = by.get("float32"), by.get("float64")
        g = lambda r, k, f: f(r[k]) if r else "–"  # noqa: E731
        mib = lambda x: f"{x:.0f}"  # noqa: E731
        rows.append(
            [
                f"{w} x {h}",
                f"{faces:,}",
                g(f32, "seconds_median", lambda s: f"**{ms(1e3 * s)}**" if (w, faces) == (512, 50000) else ms(1e3 * s)),
                g(f64, "seconds_median", lambda s: ms(1e3 * s)),
                g(f32, "first_call_seconds", sec),
                g(f32, "baseline_rss_mib", mib),
                g(f32, "first_call_peak_rss_mib", mib),
                g(f32, "peak_rss_mib", mib),
                g(f32, "peak_over_baseline_mib", lambda x: f"{x:.1f}"),
                g(f64, "peak_rss_mib", mib),
                g(f64, "peak_over_baseline_mib", lambda x: f"{x:.1f}"),
            ]
        )
    header = [
        "pixels",
        "triangles",
        "ms f32",
        "ms f64",
        "first call s (f32)",
        "RSS before, MiB (f32)",
        "first-call peak (f32)",
        "peak, timed calls (f32)",
        "+ MiB (f32)",
        "peak (f64)",
        "+ MiB (f64)",
    ]
    return table(header, rows)


def _raster_ratio(R, a, b, dtype="float32"):
    """float32 time of configuration ``a = (width, faces)`` over that of ``b``."""
    return f"{_raster_row(R, *a, dtype)['seconds_median'] / _raster_row(R, *b, dtype)['seconds_median']:.1f}"


def _raster_row(R, width, faces, dtype="float32"):
    by = _raster(R).get((width, width, faces), {})
    if dtype not in by:
        raise KeyError(f"raster_speed.json has no {width}x{width} x {faces} {dtype} row")
    return by[dtype]


# ----------------------------------------------------------------------------------
# Machine
# ----------------------------------------------------------------------------------


def t_machine(R):
    acc, perf, raster = R["acc"], R["perf"], R["raster"]
    one = lambda la: "–" if not la else f"{la[0]:.1f}"  # noqa: E731
    rows = [
        [
            "`shading_accuracy.json`",
            acc["machine"].get("cpu_model", acc["machine"].get("processor", "–")),
            acc["machine"]["cpu_count"],
            acc["machine"]["jax"],
            one(acc["machine"].get("loadavg_at_start")),
            one(acc["machine"].get("loadavg_at_end")),
            f"{acc['total_seconds']:.0f}" if "total_seconds" in acc else "–",
        ],
        [
            "`perf_shading.json`",
            perf["machine"].get("cpu_model", perf["machine"].get("processor", "–")),
            perf["machine"]["cpu_count"],
            perf["machine"]["jax"],
            one(perf["machine"].get("loadavg_at_start")),
            one(perf.get("loadavg_at_end")),
            "–",
        ],
        [
            "`raster_speed.json`",
            raster["meta"]["machine"].get("processor") or "–",
            raster["meta"]["machine"].get("cpus", "–"),
            raster["meta"].get("jax", "–"),
            one(raster["meta"].get("load_average_at_start")),
            "–",
            "–",
        ],
    ]
    header = ["results", "CPU", "cores", "JAX", "load avg (1 min) at start", "at end", "run s"]
    return table(header, rows, "llrlrrr")


# ----------------------------------------------------------------------------------
# mitsuba_spp.json
# ----------------------------------------------------------------------------------


def t_mitsuba_spp(R):
    S = R["spp"]["sphere"]
    rows = [
        [f"diffshade, supersample {r['supersample']}", sci(r["rel_rmse"]), sci(r["median_rel"]),
         f"{r['shade_s'] * 1e3:.2f} ms (+ {r['geometry_s']:.2f} s geometry once)"]
        for r in S["diffshade"]
    ]
    rows += [[f"Mitsuba, {r['spp']} spp", sci(r["rel_rmse"]), sci(r["median_rel"]), f"{r['seconds'] * 1e3:.1f} ms"]
             for r in S["mitsuba"]]
    return table(["renderer", "rel. RMSE", "median rel.", "wall time (warm)"], rows)


def t_area_samples(R):
    A = R["spp"]["area"]
    rows = [
        [f"diffshade, {r['samples']} samples", sci(r["rel_rmse"]), sci(r["median_rel"]),
         f"{r['geometry_s']:.2f} s", f"{r['shade_s'] * 1e3:.1f} ms"]
        for r in A["diffshade"]
    ]
    rows += [[f"Mitsuba, {r['spp']} spp", sci(r["rel_rmse"]), sci(r["median_rel"]), "–", f"{r['seconds'] * 1e3:.1f} ms"]
             for r in A["mitsuba"]]
    return table(["renderer", "rel. RMSE", "median rel.", "geometry stage", "shading / render"], rows)


# ----------------------------------------------------------------------------------
# film.json
# ----------------------------------------------------------------------------------


def t_film(R):
    rows = [
        [f"`{r['filter']}`", r["model"], r["supersample"], sci(r["rel_rmse"]), ms(r["render"]["median_ms"]),
         f"{r['samples_per_fitted_pixel']:.1f}", ms(r["fitted_render"]["median_ms"])]
        for r in R["film"]["rows"]
    ]
    return table(["Mitsuba's film", "diffshade", "supersample", "rel. RMSE", "render [ms]",
                  "samples per fitted pixel", "fitted pixels' render [ms]"], rows)


def _second_knob(setting):
    """An rtol row's second knob: the area light's samples, radiosity's patch count, or none."""
    if setting.get("count") is not None:
        return f"{setting['count']} patches"
    return None if setting.get("area_samples") is None else str(setting["area_samples"])


def t_rtol(R):
    rows = [[f"`{r['scene']}`", f"{r['rtol']:g}", r["supersample"], _second_knob(r) or "–",
             sci(r["estimate"]), sci(r["true"]), "yes" if r["within"] else "**no**",
             "–" if r["cheapest"] is None else f"{r['cheapest']['supersample']}"
             + ("" if _second_knob(r["cheapest"]) is None else f" / {_second_knob(r['cheapest'])}"),
             "–" if r["cost_over_cheapest"] is None else f"{r['cost_over_cheapest']:.2f}", r["renders"],
             sec(r["search_s"])] for r in R["rtol"]["rows"]]
    return table(["scene", "rtol", "supersample", "area samples / patches", "estimate", "true error", "within rtol",
                  "cheapest meeting it (ss / samples)", "cost / cheapest", "renders", "search [s]"], rows)


# default_render.json
# ----------------------------------------------------------------------------------

_DEFAULT_SETTINGS = ("one_sample", "default", "everywhere")


def _pct(x):
    return f"{100.0 * x:.2f}%"


def t_default_render(R):
    rows = [[r["light"], f"`{r['filter']}`", *(_pct(r[k]["rel_rmse"]) for k in _DEFAULT_SETTINGS), _pct(r["noise_rel_rmse"]),
             f"{r['refined_share']:.0%}", *(sec(r[k]["seconds"]) for k in _DEFAULT_SETTINGS)]
            for r in R["default"]["rows"]]
    s = R["default"]["config"]["edge_supersample"]
    return table(["light", "film", "1 sample: rel. RMSE", "**default**", f"{s} x {s}", "Mitsuba's noise", "pixels refined",
                  "1 sample [s]", "default [s]", f"{s} x {s} [s]"], rows)


def t_default_render_threshold(R):
    default = R["default"]["config"]["edge_threshold"]
    rows = [[r["light"], f"**{r['threshold']:g}** (default)" if r["threshold"] == default else f"{r['threshold']:g}",
             f"{r['refined_share']:.0%}", _pct(r["rel_rmse"]), sec(r["seconds"])] for r in R["default"]["thresholds"]]
    return table(["light (box film)", "EDGE_THRESHOLD", "pixels refined", "rel. RMSE vs Mitsuba", "default render [s]"], rows)


def t_default_render_cost(R):
    rows = [[f"{r['size']}²", f"{r['refined_share']:.0%}",
             *(f"{_pct(r[k]['rel_rmse'])} in {sec(r[k]['seconds'])} s" for k in _DEFAULT_SETTINGS)]
            for r in R["default"]["cost"]]
    s = R["default"]["config"]["edge_supersample"]
    return table(["film", "pixels refined", "1 sample", "**default**", f"{s} x {s} everywhere"], rows)


# raytrace.json
# ----------------------------------------------------------------------------------


def _rt_row(r, first):
    return [first, _pct(r["rel_rmse"]), sci(r["cut_rms"]), ratio(r["cut"]), r["nodes"], sec(r["trace_s"]), sec(r["first_s"]),
            ms(r["warm_ms"])]


_RT_HEADER = ["rel. RMSE vs depth 12", "cut, RMS", "cut, largest", "nodes", "trace [s]", "first call [s]", "warm [ms]"]


def t_raytrace_depth(R):
    default = R["rt"]["config"]["default_depth"]
    rows = [_rt_row(r, f"**{r['depth']}** (default)" if r["depth"] == default else str(r["depth"])) for r in R["rt"]["depth"]]
    return table(["depth", *_RT_HEADER], rows)


def t_raytrace_cutoff(R):
    default = R["rt"]["config"]["default_cutoff"]
    rows = [_rt_row(r, f"**{r['cutoff']:g}** (default)" if r["cutoff"] == default else f"{r['cutoff']:g}")
            for r in R["rt"]["cutoff"]]
    return table([f"cutoff (depth {R['rt']['config']['cutoff_depth']})", *_RT_HEADER], rows)


def t_raytrace_backend(R):
    rows = [[f"`{r['backend']}`", sec(r["trace_s"]), sec(r["first_s"]), ms(r["warm_ms"])] for r in R["rt"]["backend"]]
    return table(["back-end (default depth)", "trace [s]", "first call [s]", "warm [ms]"], rows)


def t_raytrace_bundles(R):
    default = R["rt"]["config"].get("default_bundles")
    rows = []
    for r in R["rt"]["bundles"]:
        rays = f"**{r['rays']}** (`True`)" if r["rays"] == default and r["width"] is None else str(r["rays"])
        width = f"default: {r['width_used']:.3f}" if r["width"] is None else f"{r['width']:g}"
        rows.append([rays, width, _pct(r["rel_rmse"]), _pct(r["bias"]), sec(r["trace_s"]), sec(r["first_s"]), ms(r["warm_ms"])])
    return table(["rays per light", "kernel width", "rel. RMSE vs mirror image", "bias", "prepare [s]", "first call [s]",
                  "warm [ms]"], rows)


# ----------------------------------------------------------------------------------
# textures.json
# ----------------------------------------------------------------------------------


def t_textures_filtering(R):
    rows = [[f"`{r['filter']}`", _pct(r["rel_rmse"]), _pct(r["rel_rmse_far"]), _pct(r["rel_rmse_near"]),
             ms(r["lookup"]["median_ms"]), f"{r['lookups']:,}"] for r in R["tex"]["filtering"]["rows"]]
    return table(["filter (one lookup a pixel)", "rel. RMSE", "far half", "near half", "lookup [ms]", "lookups"], rows)


def t_textures_efros_leung(R):
    e = R["tex"]["efros_leung"]
    rows = [[f"`{m}`", sec(e["seconds"][m])] for m in ("naive", "vectorised")]
    rows.append(["speed-up", f"{e['speedup']:.1f}x"])
    rows.append(["the same texture", "yes" if e["identical"] else "**no**"])
    return table([f"Efros-Leung: {e['exemplar']}² exemplar, {e['output']}² texture, window {e['window']}", "seconds"],
                 rows)


def _tex_row(R, filt):
    (row,) = [r for r in R["tex"]["filtering"]["rows"] if r["filter"] == filt]
    return row


def _perf_checks(R):
    """The per-call checks of perf_shading.json's run (float32 or float64) where they cost the largest share."""
    return max((r["call_checks"] for r in R["perf"]["runs"].values()), key=lambda c: c["share"])


def _film(R, kind, model, s):
    (row,) = [r for r in R["film"]["rows"] if (r["filter"], r["model"], r["supersample"]) == (kind, model, s)]
    return row


# ----------------------------------------------------------------------------------
# backend_speed.json
# ----------------------------------------------------------------------------------


def t_backend_primary(R):
    rows = []
    for r in R["backend"]["primary"]:
        jax_ms = r.get("jax_ms")
        rows.append([f"{r['film']}²", f"{r['faces']:,}", ms(jax_ms), ms(r["mitsuba_ms"]), ms(r["build_ms"]),
                     ratio(jax_ms / r["mitsuba_ms"], 1) if jax_ms else "–", r.get("face_id_mismatch", "–")])
    return table(["film", "triangles", "JAX raster [ms]", "Mitsuba cast [ms]", "Mitsuba BVH build [ms]",
                  "JAX / Mitsuba", "face ids differing"], rows)


def t_backend_shadow(R):
    rows = []
    for r in R["backend"]["shadow"]:
        jax_ms = r.get("jax_ms")
        rows.append([f"{r['rays']:,}", f"{r['faces']:,}", ms(jax_ms), ms(r["mitsuba_ms"]),
                     ratio(jax_ms / r["mitsuba_ms"], 1) if jax_ms else "–", r.get("disagree", "–")])
    return table(["shadow rays", "triangles", "JAX brute force [ms]", "Mitsuba [ms]", "JAX / Mitsuba", "answers differing"], rows)


# ----------------------------------------------------------------------------------
# fit_vs_mitsuba.json and fit_accuracy.json (material fitting, docs section 6)
# ----------------------------------------------------------------------------------


def _fvm(R):
    return R["fvm"]["problems"]


def _never(x, fmt):
    return "never" if x is None else fmt(x)


def _max_rel_stderr(problem, row):
    """Largest standard error relative to the true value, over every fitted channel."""
    out = 0.0
    for k in problem["fitted"]:
        for e, t in zip(row["stderr"][k], problem["truth"][k]):
            out = max(out, e / t)
    return out


def t_fit_gradient(R):
    rows = []
    for name, p in _fvm(R).items():
        for g in p["gradient_check"]:
            rows.append([name, f"`{g['key']}`[{g['channel']}]", f"{g['at']:.3g}", sci(g["ad"], 4), sci(g["fd"], 4),
                         sci(g["rel_diff"], 1)])
    return table(["problem", "Mitsuba parameter", "at", "prb AD gradient", "finite difference", "rel. difference"], rows,
                 "llrrrr")


def t_fit_mitsuba(R):
    rows = []
    for name, p in _fvm(R).items():
        for r in p["mitsuba"]:
            rows.append([name, f"{r['lr']:g}", _decay(r), r["spp"], ms(1e3 * r["median_iteration_s"]),
                         _never(r["reach_iter_rest"], str), _never(r["reach_s_rest"], sec), _never(r["reach_warm_s_rest"], sec),
                         _never(r["reach_iter_hold10"], str), sci(r["final_error"]), sci(r["best_error"])])
    return table(["problem", "lr", "lr decay", "spp", "ms / iteration", "<= 1 % for good from iteration", "time to it [s]",
                  "warm [s]", "<= 1 % for 10 iterations from", "final error", "best error"], rows, "lrlrrrrrrrr")


def _decay(r):
    """The learning-rate schedule of a Mitsuba run: constant, or decaying to a fraction of it."""
    d = r.get("decay")
    return "constant" if not d else f"to {d:g} x"


def t_fit_diffshade(R):
    rows = []
    for name, p in _fvm(R).items():
        for r in p["diffshade"]:
            s = r["seconds"]
            rows.append([name, r["supersample"], r["iterations"], _never(r["reach_iter_rest"], str), sci(r["final_error"]),
                         sci(_max_rel_stderr(p, r)), f"{r['channels_within_2_stderr']} of {r['channels']}",
                         sec(s["geometry"]), sec(s["compile"]), sec(s["init"]),
                         sec(s["solve"]), sec(s["uncertainty"]), sec(r["total_s"])])
    return table(["problem", "supersample", "steps", "<= 1 % from step", "final error", "largest stderr / value",
                  "values within 2 stderr of the truth", "geometry [s]", "compile [s]", "start [s]", "solve [s]",
                  "stderr [s]", "total [s]"], rows)


def t_fit_ratio(R):
    def mit(b):
        return "never" if b is None else (f"{b['seconds']:.2f} s (lr {b['lr']:g}" + ("" if not b.get("decay") else
                                          f" decaying to {b['decay']:g} x") + f", {b['spp']} spp, iteration {b['iteration']})")

    def dif(d, digits=2):
        return "never" if d is None else f"{d['seconds']:.{digits}f} s (supersample {d['supersample']})"

    rows = []
    for name, p in _fvm(R).items():
        r = p["ratio_rest"]
        rows.append([
            name, mit(p["best_rest"]), dif(p["diffshade_rest"]), "–" if r is None else f"**{r:.1f}**",
            "–" if r is None else ("met" if r >= 10 else "**not met**"),
            mit(p["best_warm_rest"]), dif(p["diffshade_warm_rest"], 3),
            _never(p["warm_ratio_rest"], lambda x: f"{x:.1f}"), _never(p["solve_ratio_rest"], lambda x: f"{x:.0f}"),
            _never(p["cpu_ratio_rest"], lambda x: f"{x:.1f}"),
        ])
    return table(["problem", "Mitsuba's best: time to 1 % for good (JIT incl.)", "diffshade's best: whole fit call",
                  "ratio", "10x goal", "Mitsuba's best, warm", "diffshade's best, warm (start + solve)", "warm ratio",
                  "solve-only ratio", "CPU-time ratio"], rows, "llllllllll")


def t_fit_accuracy(R):
    rows = []
    for r in R["facc"]["rows"]:
        s = r["seconds"]
        rows.append([f"{r['size']}²", r["dtype"], r["target"], sci(r["max_rel_error"]),
                     f"{r['iterations']}" + ("" if r["converged"] else " (not converged)"),
                     sec(s["geometry"]), sec(s["compile"]), sec(s["init"]), sec(s["solve"]), sec(r["wall_s"])])
    return table(["film", "dtype", "target", "max rel. error", "steps", "geometry [s]", "compile [s]", "start [s]",
                  "solve [s]", "total [s]"], rows, "lllrrrrrrr")


def _facc(R, target, dtype):
    return [r for r in R["facc"]["rows"] if r["target"] == target and r["dtype"] == dtype]


def _fit_load(R):
    runs = [r["loadavg_after"][0] for p in _fvm(R).values() for r in p["mitsuba"] + p["diffshade"] if r.get("loadavg_after")]
    return _range(runs)


# ----------------------------------------------------------------------------------
# Every result: when it ran, against which commit, and how long it took
# ----------------------------------------------------------------------------------


def _wall_s(data):
    """The run's wall seconds: the provenance record's, else the script's own total."""
    candidates = [(data.get("provenance") or {}).get("wall_s")] + [data.get(k) for k in ("wall_s", "total_seconds",
                                                                                        "wall_seconds")]
    return next((v for v in candidates if isinstance(v, (int, float))), None)


def t_runs(R):
    rows = []
    for key, name in FILES.items():
        if not (R.dir / name).exists():
            rows.append([f"`{name}`", "not run yet", "–", "–"])
            continue
        data = R[key]
        record = data.get("provenance") or {}
        wall = _wall_s(data)
        commit = (record.get("commit") or "")[:10]
        dirty = " (+ uncommitted edits)" if record.get("uncommitted") else ""
        rows.append([f"`{name}`", f"`{commit}`{dirty}" if commit else "–", record.get("finished_utc", "–"),
                     "–" if wall is None else f"{wall:.0f}"])
    return table(["results", "commit", "finished (UTC)", "run [s]"], rows, "lllr")


# ----------------------------------------------------------------------------------
# radiosity.json, the short form (README and docs/radiosity.md; benchmarks.md has the full tables)
# ----------------------------------------------------------------------------------


def _rad_row(R, count):
    """The row of radiosity.json's patch-count sweep that asked for ``count`` patches."""
    counts = R["rad"]["config"]["counts"]
    if count not in counts:
        raise KeyError(f"radiosity.json's sweep has no count {count} (it has {counts})")
    return R["rad"]["count"][counts.index(count)]


def _rad_hr(R, count, eps=None):
    """The hierarchical row of ``count`` at ``eps`` (None: the default eps, the first row of that count)."""
    rows = [r for r in R["rad"]["hierarchical"] if r["count_asked"] == count]
    if eps is not None:
        rows = [r for r in rows if abs(r["eps"] - eps) <= 1e-12]
    if not rows:
        raise KeyError(f"no hierarchical radiosity row at count {count}, eps {eps}")
    return rows[0]


def _rad_default_value(path, fmt, **selector):
    """A ``VALUES`` entry: the field ``path`` (``"gather.wall_max"``) of the ``_rad_default`` row ``selector`` picks, formatted."""

    def value(R):
        x = _rad_default(R, **selector)
        for key in path.split("."):
            x = x[key]
        return format(x, fmt)

    return value


def _rad_default(R, count=None, form_factors="hemicube", samples=None, resolution=None, segments=False):
    """A row of radiosity.json's defaults: the count sweep (``count``), or the form-factor rows at the default count.

    ``segments``: the contour row whose visibility is the segments' mean alone (``visibility_tol`` None);
    otherwise the rows with the kernel-weighted samples (the default).
    """
    if count is not None:
        rows = [r for r in R["rad"]["default"] if r["count_asked"] == count]
    else:
        rows = [r for r in R["rad"]["default_method"] if r["form_factors"] == form_factors
                and (samples is None or r["samples"] == samples)
                and (resolution is None or r["hemicube_resolution"] == resolution)
                and (form_factors != "contour" or (r.get("visibility_tol", 0) is None) == segments)]
    if not rows:
        raise KeyError(f"radiosity.json has no default row for count={count}, {form_factors}, samples={samples}, "
                       f"resolution={resolution}")
    return rows[0]


def t_radiosity_walls(R):
    rows = [[r["patches"], f"{r['gather']['wall_max']:.1%}", f"{r['gather']['box_max']:.1%}",
             f"{r['gather']['rel_rmse']:.1%}", f"{r['gouraud']['wall_max']:.1%}", f"{r['gouraud']['rel_rmse']:.1%}",
             sec(r["form_factors_s"]), sec(r["gbuffer_s"]), sec(r["render_first_s"]), sec(r["total_s"])]
            for r in R["rad"]["default"]]
    return table(["patches", "gather: largest wall error", "gather: largest box error", "gather: rel. RMSE",
                  "Gouraud: largest wall error", "Gouraud: rel. RMSE", "form factors [s]", "G-buffer + gather [s]",
                  "first render [s]", "total [s]"], rows)


# ----------------------------------------------------------------------------------
# mitsuba_agreement.json (docs/mitsuba.md: the cases of tests/test_mitsuba.py)
# ----------------------------------------------------------------------------------

_DELTA_LIGHTS = ("directional", "point", "attenuated_point", "spot")
# (row, which cases): every case lands in the first group that takes it; the rest get a row each.
AGREEMENT_GROUPS = (
    ("constant x diffuse", lambda c: c.get("light") == "constant" and c.get("material") == "diffuse"),
    ("export: constant x Phong (any form), against diffshade's own reference()",
     lambda c: c.get("light") == "constant" or c["test"] == "test_export_of_the_ambient_term"),
    ("directional / point / attenuated / spot x diffuse",
     lambda c: c.get("light") in _DELTA_LIGHTS and c.get("material") == "diffuse"),
    ("same lights x classic / Blinn", lambda c: c.get("light") in _DELTA_LIGHTS and c.get("material") in ("classic", "blinn")),
    ("same lights x modified", lambda c: c.get("light") in _DELTA_LIGHTS and c.get("material") == "modified"),
    ("area x diffuse / classic / Blinn", lambda c: c.get("light") == "area" and c.get("material") != "modified"),
    ("area x modified", lambda c: c.get("light") == "area"),
    ("non-square films, every fov_axis", lambda c: c["test"] == "test_non_square_films"),
    ("hard shadows (point, spot, directional)", lambda c: c["test"] == "test_hard_shadows"),
    ("soft shadows (area light)", lambda c: c["test"] == "test_soft_shadows_under_an_area_light"),
    ("OBJ cube, rotated and scaled", lambda c: c["test"] == "test_obj_mesh_with_a_scaled_rotated_to_world"),
    ("zero-intensity emitter, rectangle seen from behind",
     lambda c: c["test"] == "test_zero_intensity_emitter_and_one_sided_rectangle_seen_from_behind"),
)


def _agreement_groups(R):
    groups = {}
    for row in R["agree"]["cases"]:
        key = {**row.get("params", {}), "test": row.get("test", "")}
        name = next((g for g, take in AGREEMENT_GROUPS if take(key)), row["label"])
        groups.setdefault(name, []).append(row)
    return groups


def _span(values):
    """``1.1e-3 – 2.0e-3``, or one number where they agree to the digits shown."""
    values = [v for v in values if v is not None]
    if not values:
        return "–"
    lo, hi = short(min(values)), short(max(values))
    return lo if lo == hi else f"{lo} – {hi}"


def t_mitsuba_agreement(R):
    default_ss = R["agree"]["settings"].get("SUPERSAMPLE", 1)
    rows = []
    for name, cases in _agreement_groups(R).items():
        ss = sorted({c.get("settings", {}).get("supersample", default_ss) for c in cases})
        passed = sum(bool(c["passed"]) for c in cases)
        rows.append([name, len(cases), " / ".join(f"{s} x {s}" for s in ss),
                     _span([c.get("rel_rmse") for c in cases]), _span([c.get("median_rel") for c in cases]),
                     _span([c.get("noise_rel_rmse") for c in cases]),
                     _span([(c.get("agreement") or {}).get("bias") for c in cases]),
                     "all" if passed == len(cases) else f"**{passed} of {len(cases)}**"])
    return table(["case", "cases", "diffshade supersample", "rel. RMSE", "median rel.", "Mitsuba noise",
                  "bias (rel. mean error)", "within the test's bounds"], rows, "lrlrrrrl")


def _integration(R, s):
    return next(r for r in R["agree"]["pixel_integration"]["rows"] if r["supersample"] == s)["rel_rmse"]


def _rmse_over_noise(R):
    return [c["rel_rmse"] / c["noise_rel_rmse"] for c in R["agree"]["cases"] if c.get("noise_rel_rmse")]


def t_cold_start(R):
    c = R["cold"]
    goals = {"first": 2.5, "second": 1.0}
    rows = []
    for kind, label in (("first", "first process (empty cache)"), ("second", "second process (warm cache)"),
                        ("uncached", "cache off"), ("uncached_xla_defaults", "cache off, XLA's default CPU emitters")):
        if kind not in c["median"]:
            continue
        m = c["median"][kind]
        sd = m["seconds"]
        goal = goals.get(kind)
        rows.append([label, sec(m["fit_s"]), sec(sd["geometry"]), sec(sd["init"]), sec(sd["compile"]), sec(sd["solve"]),
                     sec(m["process_s"]), "–" if goal is None else (f"<= {goal:g} s: " + ("met" if m["fit_s"] <= goal
                                                                                          else "**not met**"))])
    return table(["process", "fitting [s]", "geometry", "start scan", "compile", "solve", "whole process [s]", "goal"], rows,
                 "lrrrrrrl")


TABLES = {
    "machine": t_machine,
    "cold-start": t_cold_start,
    "tessellation": t_tessellation,
    "shading-cost": t_shading_cost,
    "phong-vs-gouraud": t_phong_vs_gouraud,
    "analytic": t_analytic,
    "convergence": t_convergence,
    "default-level": t_default_level,
    "default-level-cost": t_default_level_cost,
    "effects": t_effects,
    "supersampling": t_supersampling,
    "float32-64": t_float32_64,
    "float-summary": t_float_summary,
    "perf-agreement": t_perf_agreement,
    "perf-shading": t_perf_shading,
    "jacobian": t_jacobian,
    "single-ops": t_single_ops,
    "raster": t_raster,
    "mitsuba-spp": t_mitsuba_spp,
    "area-samples": t_area_samples,
    "film": t_film,
    "rtol": t_rtol,
    "default-render": t_default_render,
    "raytrace-depth": t_raytrace_depth,
    "raytrace-cutoff": t_raytrace_cutoff,
    "raytrace-backend": t_raytrace_backend,
    "raytrace-bundles": t_raytrace_bundles,
    "textures-filtering": t_textures_filtering,
    "textures-efros-leung": t_textures_efros_leung,
    "default-render-cost": t_default_render_cost,
    "default-render-threshold": t_default_render_threshold,
    "backend-primary": t_backend_primary,
    "backend-shadow": t_backend_shadow,
    "fit-gradient": t_fit_gradient,
    "fit-mitsuba": t_fit_mitsuba,
    "fit-diffshade": t_fit_diffshade,
    "fit-ratio": t_fit_ratio,
    "fit-accuracy": t_fit_accuracy,
    "mitsuba-agreement": t_mitsuba_agreement,
    "radiosity-walls": t_radiosity_walls,
    "runs": t_runs,
}


def _radiosity_tables(R):
    """benchmarks/radiosity.py's own ``tables`` (standard library only), loaded by path."""
    import importlib.util  # noqa: PLC0415

    spec = importlib.util.spec_from_file_location("_radiosity_bench", ROOT / "benchmarks" / "radiosity.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.tables(R["rad"])


for _name in ("default", "default-method", "cbox", "hierarchical", "count", "samples", "method", "solvers",
              "solver-detail", "growth", "reference"):
    TABLES[f"radiosity-{_name}"] = lambda R, _n=_name: _radiosity_tables(R)[f"radiosity-{_n}"].strip("\n")


def _cold_seconds(process: str, phase: str | None = None):
    """The value of a cold-start median: a process's fitting seconds, or one phase of them."""

    def value(R):
        m = R["cold"]["median"][process]
        return f"{m['fit_s'] if phase is None else m['seconds'][phase]:.2f}"

    return value


# ----------------------------------------------------------------------------------
# Single numbers quoted in the prose
# ----------------------------------------------------------------------------------


def _f32(R):
    return R["perf"]["runs"]["float32"]


def _ops(R, dtype="float32"):
    return R["perf"]["runs"][dtype]["elementwise_ms"]


def _range(xs, digits=1):
    """``lo to hi``, or one number where the two agree to ``digits``."""
    lo, hi = f"{min(xs):.{digits}f}", f"{max(xs):.{digits}f}"
    return lo if lo == hi else f"{lo} to {hi}"


def _verdict(R, part):
    """'met in float32 and float64', 'met in float32, not in float64', ... for a goal of perf_shading."""
    met = [run["dtype"] for run in _runs(R) if run[part]["meets_goal"]]
    missed = [run["dtype"] for run in _runs(R) if not run[part]["meets_goal"]]
    if not missed:
        return "met in " + " and ".join(met)
    if not met:
        return "**not met** in " + " or ".join(missed)
    return f"met in {' and '.join(met)}, **not met** in {' or '.join(missed)}"


def _design_8ms(R, target=8.0):
    """The 8 ms for 3 Phong lights at 512^2 of DESIGN.md, against the float32 medians."""
    s = _f32(R)["shading"]
    d, b = s["diffshade_ms"], s["bare_ms"]
    d_min = s["timings"]["diffshade"]["min_ms"]
    who = lambda x: "met" if x <= target else "not met"  # noqa: E731
    return (
        f"is {who(b)} by the bare expression ({b:.1f} ms median) and {who(d)} by diffshade "
        f"({d:.1f} ms median, {d_min:.1f} ms at best)"
    )


def _effect_step(R, k, dtype="float32"):
    """What row k of the effects table adds to row k - 1, in ms."""
    rows = _effects(R)
    return rows[k][f"ms_per_frame_{dtype}"] - rows[k - 1][f"ms_per_frame_{dtype}"]


def _div(a, b, digits=1):
    return f"{a / b:.{digits}f}"


def _sh(R):
    return _f32(R)["shading"]


DOT_SUM, DOT_WRITTEN = "dot3 as sum(a * b, axis=-1)", "dot3 as x x + y y + z z"


def _f64_over_f32(R, width, faces):
    return _raster_row(R, width, faces, "float64")["seconds_median"] / _raster_row(R, width, faces)["seconds_median"]


def _max_added(R, dtype):
    return f"{max(r['peak_over_baseline_mib'] for r in R['raster']['results'] if r['dtype'] == dtype):.0f}"


def _slopes(R, shading, families=("icosphere", "uv_sphere"), key="slope_rel_rmse_all"):
    """The convergence slopes of ``shading`` over ``families`` and every n."""
    return [c[key] for c in R["acc"]["convergence"] if c["shading"] == shading and c["family"] in families
            and c[key] is not None]


def _same_gouraud_slopes(R):
    """Largest difference of Gouraud's slope (all levels) between exact and mean-rule vertex normals, per n."""
    by = {(c["family"], c["n"]): c["slope_rel_rmse_all"] for c in R["acc"]["convergence"] if c["shading"] == "gouraud"}
    return max(abs(v - by[("icosphere", n)]) for (f, n), v in by.items() if f == "icosphere_analytic")


def _below_goal(R, shading):
    """Where ``shading`` on the icospheres meets the 0.1 % goal: 'only at level 6 and only for n = 10', ..."""
    acc = R["acc"]
    tol = acc["config"]["tolerance_rel_rmse"]
    hits = sorted({(r["knob"], int(r["n"])) for r in _tess(acc, "icosphere", shading) if r["rel_rmse"] < tol})
    if not hits:
        return "at no level tested"
    levels = sorted({k for k, _ in hits})
    ns = sorted({n for _, n in hits})
    where = f"from level {levels[0]}" if len(levels) > 1 else f"only at level {levels[0]}"
    every = len(ns) == len(_exponents(acc))
    return where + ("" if every else " and only for n = " + ", ".join(map(str, ns)))


def _backend_speedups(R):
    """JAX time over Mitsuba's, every cell of backend_speed.json that timed both."""
    cells = R["backend"]["primary"] + R["backend"]["shadow"]
    return [c["jax_ms"] / c["mitsuba_ms"] for c in cells if c.get("jax_ms") and c.get("mitsuba_ms")]


def _backend_verdict(R):
    x = _backend_speedups(R)
    faster = sum(v > 1 for v in x)
    lead = "in every measured cell" if faster == len(x) else f"in {faster} of {len(x)} measured cells"
    return f"faster {lead}, by {min(x):.1f}x to {max(x):.0f}x"


def _ss_per_sample(R, dtype):
    rows = _supersampling(R)
    return [r[f"ms_per_frame_{dtype}"] / rows[0][f"ms_per_frame_{dtype}"] / r["samples_per_pixel"] for r in rows[1:]]


def _ss_level_error(R):
    ss = R["acc"]["supersampling"]
    return _tess(R["acc"], "icosphere", "phong", ss["n"], ss["level"])[0]["rel_rmse"]


VALUES = {
    # ray tracing
    "tex.size": lambda R: str(R["tex"]["filtering"]["setup"]["texture"]),
    "tex.pixels": lambda R: str(R["tex"]["filtering"]["setup"]["pixels"]),
    "tex.texels_max": lambda R: f"{R['tex']['filtering']['setup']['texels_per_pixel_range'][1]:.0f}",
    "tex.trilinear_rmse": lambda R: _pct(_tex_row(R, "trilinear")["rel_rmse"]),
    "tex.bilinear_rmse": lambda R: _pct(_tex_row(R, "bilinear")["rel_rmse"]),
    "tex.trilinear_far": lambda R: _pct(_tex_row(R, "trilinear")["rel_rmse_far"]),
    "tex.trilinear_cost": lambda R: f"{_tex_row(R, 'trilinear')['lookup']['median_ms'] / _tex_row(R, 'bilinear')['lookup']['median_ms']:.1f}",
    "tex.el_speedup": lambda R: f"{R['tex']['efros_leung']['speedup']:.0f}",
    "rt.size": lambda R: "{} x {}".format(*R["rt"]["config"]["size"]),
    "rt.backend_diff": lambda R: short(R["rt"]["backend_rel_diff"]),
    "rt.fit_error": lambda R: short(R["rt"]["fit"]["error"]),
    "rt.bundles_default_rmse": lambda R: _pct(next(r for r in R["rt"]["bundles"] if r["rays"] == R["rt"]["config"]["default_bundles"]
                                                   and r["width"] is None)["rel_rmse"]),
    "rt.whitted_warm_plain": lambda R: ms(R["rt"]["whitted_bundles"]["0"]["warm_ms"]),
    "rt.whitted_warm_bundles": lambda R: ms(R["rt"]["whitted_bundles"][str(R["rt"]["config"]["default_bundles"])]["warm_ms"]),
    "rt.whitted_trace_plain": lambda R: sec(R["rt"]["whitted_bundles"]["0"]["trace_s"]),
    "rt.whitted_trace_bundles": lambda R: sec(R["rt"]["whitted_bundles"][str(R["rt"]["config"]["default_bundles"])]["trace_s"]),
    "rt.fit_seconds": lambda R: f"{R['rt']['fit']['seconds']:.0f}",
    "rt.fit_retraces": lambda R: str(R["rt"]["fit"]["retraces"]),
    **{f"rt.{key}_{d}": (lambda R, d=d, key=key: _pct(next(r for r in R["rt"]["depth"] if r["depth"] == d)[
        "rel_rmse" if key == "rmse" else "cut_rms"])) for d in (5, 8) for key in ("rmse", "cut_rms")},
    "rt.default_rmse": lambda R: _pct(next(r for r in R["rt"]["depth"] if r["depth"] == R["rt"]["config"]["default_depth"])["rel_rmse"]),
    # accuracy
    "acc.phong_ms_range": lambda R: _range(
        [next(iter(v.values()))["ms_per_frame_float32"] for k, v in _meshes(R["acc"]).items() if k[3] == "phong"]
    ),
    "acc.phong_gouraud_err_ratio": lambda R: _range(_phong_gouraud_ratios(R)[0], 1),
    "acc.phong_gouraud_time_ratio_max": lambda R: f"{max(_phong_gouraud_ratios(R)[1]):.1f}",
    "acc.flat_best_rel_rmse": lambda R: f"{min(r['rel_rmse'] for r in _tess(R['acc'], shading='flat')):.1%}",
    "acc.gouraud_meets_goal": lambda R: _below_goal(R, "gouraud"),
    "acc.flat_meets_goal": lambda R: _below_goal(R, "flat"),
    "acc.exact_normals_gain_level5": lambda R: _div(
        _tess(R["acc"], "icosphere", "phong", 50.0, 5)[0]["rel_rmse"],
        _tess(R["acc"], "icosphere_analytic", "phong", 50.0, 5)[0]["rel_rmse"],
    ),
    "acc.interior_pixels": lambda R: " to ".join(f"{f(r['interior_pixels'] for r in R['acc']['tessellation']):,}"
                                                 for f in (min, max)),
    # convergence slopes
    "conv.flat.all": lambda R: _range(_slopes(R, "flat"), 2),
    "conv.flat.finest3": lambda R: _range(_slopes(R, "flat", key="slope_rel_rmse_finest3"), 2),
    "conv.gouraud.all": lambda R: _range(_slopes(R, "gouraud"), 1),
    "conv.gouraud.finest3": lambda R: _range(_slopes(R, "gouraud", key="slope_rel_rmse_finest3"), 1),
    "conv.gouraud.exact_normals_diff": lambda R: f"{_same_gouraud_slopes(R):.2f}",
    "conv.phong.second_order": lambda R: _range(_slopes(R, "phong", ("uv_sphere", "icosphere_analytic")), 1),
    "conv.phong.icosphere": lambda R: _range(_slopes(R, "phong", ("icosphere",)), 1),
    "conv.phong.icosphere_finest3": lambda R: _range(_slopes(R, "phong", ("icosphere",), "slope_rel_rmse_finest3"), 1),
    # effects
    "effects.size": lambda R: str(R["acc"]["effects"]["size"]),
    "effects.forced_over_specialised": lambda R: _div(*(r["ms_per_frame_float32"] for r in _effects(R)[1::-1])),
    "effects.forced_over_specialised_f64": lambda R: _div(*(r["ms_per_frame_float64"] for r in _effects(R)[1::-1])),
    "effects.forced_max_abs_diff": lambda R: str(_effects(R)[1].get("max_abs_diff_vs_specialised", "–")),
    "effects.point_step_f32": lambda R: f"{_effect_step(R, 3):.1f}",
    "effects.spot_step_f32": lambda R: f"{_effect_step(R, 4):.1f}",
    "effects.point_step_f64": lambda R: f"{_effect_step(R, 3, 'float64'):.1f}",
    "effects.spot_step_f64": lambda R: f"{_effect_step(R, 4, 'float64'):.1f}",
    # supersampling
    "ss.error_s1_over_s2": lambda R: _div(*(r["rel_rmse_vs_exact_s8"] for r in _supersampling(R)[:2])),
    "ss.time_s2_over_s1": lambda R: _div(*(r["ms_per_frame_float32"] for r in _supersampling(R)[1::-1])),
    "ss.s1_rel_rmse": lambda R: f"{_supersampling(R)[0]['rel_rmse_vs_exact_s8']:.0%}",
    "ss.level": lambda R: str(R["acc"]["supersampling"]["level"]),
    "ss.level_error": lambda R: f"{_ss_level_error(R):.2%}",
    "ss.mesh_floor": lambda R: f"{min(r['mesh_vs_exact_same_s_rel_rmse'] for r in _supersampling(R) if r['s'] >= 3):.1%}",
    "ss.f32_per_sample_max": lambda R: f"{max(_ss_per_sample(R, 'float32')):.1f}",
    "ss.f64_per_sample_range": lambda R: _range(_ss_per_sample(R, "float64"), 1),
    # performance
    "perf.shading_verdict": lambda R: _verdict(R, "shading"),
    "perf.jacobian_verdict": lambda R: _verdict(R, "jacobian"),
    "perf.design_8ms": _design_8ms,
    "perf.f32.inside_jit_ratio": lambda R: f"{_f32(R)['shading']['diffshade_inside_jit_ms'] / _f32(R)['shading']['bare_ms']:.2f}",
    "perf.f32.call_overhead_ms": lambda R: f"{_sh(R)['diffshade_ms'] - _sh(R)['diffshade_inside_jit_ms']:.1f}",
    "perf.f32.gap_ms": lambda R: f"{_f32(R)['shading']['diffshade_ms'] - _f32(R)['shading']['bare_ms']:.1f}",
    "perf.f32.exp_log_over_bare": lambda R: f"{_f32(R)['shading']['bare_exp_log_pow_ms'] / _f32(R)['shading']['bare_ms']:.2f}",
    "perf.f32.prepare_s": lambda R: f"{_f32(R)['prepare_s']:.1f}",
    "perf.f32.dot_sum_over_written": lambda R: _div(*(_ops(R)[k] for k in (DOT_SUM, DOT_WRITTEN))),
    "perf.f64.dot_sum_over_written": lambda R: _div(*(_ops(R, "float64")[k] for k in (DOT_SUM, DOT_WRITTEN))),
    "perf.f32.pow_over_exp_log": lambda R: f"{_ops(R)['power(x, n)'] / _ops(R)['exp(n log x)']:.1f}",
    # geometry stage
    "raster.512.50k.f32_ms": lambda R: f"{1e3 * _raster_row(R, 512, 50000)['seconds_median']:.0f}",
    "raster.512.50k.f64_ms": lambda R: f"{1e3 * _raster_row(R, 512, 50000, 'float64')['seconds_median']:.0f}",
    "raster.tri_ratio_128": lambda R: _raster_ratio(R, (128, 50000), (128, 980)),
    "raster.tri_ratio_512": lambda R: _raster_ratio(R, (512, 50000), (512, 980)),
    "raster.pix_ratio_50k": lambda R: _raster_ratio(R, (512, 50000), (128, 50000)),
    "raster.pix_ratio_1k": lambda R: _raster_ratio(R, (512, 980), (128, 980)),
    "raster.first_call_range": lambda R: _range([r["first_call_seconds"] for r in R["raster"]["results"]]),
    "raster.f64_over_f32_512_max": lambda R: f"{max(_f64_over_f32(R, 512, f) for f in (980, 9680, 50000)):.1f}",
    "raster.baseline_rss": lambda R: f"{statistics.median(r['baseline_rss_mib'] for r in R['raster']['results']):.0f}",
    "raster.max_over_baseline_f32": lambda R: _max_added(R, "float32"),
    "raster.max_over_baseline_f64": lambda R: _max_added(R, "float64"),
    "backend.verdict": _backend_verdict,
    "backend.mitsuba_startup_s": lambda R: f"{R['backend']['mitsuba_startup_ms'] / 1e3:.1f}",
    # Mitsuba spp and area samples
    "spp.size": lambda R: str(R["spp"]["sphere"]["size"]),
    "spp.to_match": lambda R: f"{R['spp']['sphere']['spp_to_match']:.0f}",
    "spp.seconds_to_match": lambda R: f"{R['spp']['sphere']['seconds_to_match'] * 1e3:.0f}",
    "spp.slope": lambda R: f"{R['spp']['sphere']['mitsuba_slope']:.2f}",
    "spp.diffshade_rel_rmse": lambda R: sci(R["spp"]["sphere"]["diffshade"][0]["rel_rmse"]),
    "spp.mitsuba_first_s": lambda R: f"{R['spp']['sphere']['mitsuba_first_render_s']:.2f}",
    "area.size": lambda R: str(R["spp"]["area"]["size"]),
    "area.reference_noise": lambda R: sci(R["spp"]["area"]["reference_noise_rel_rmse"]),
    "area.reference_spp": lambda R: R["spp"]["area"]["reference"].split("x ")[-1].split(" spp")[0],
    # material fitting
    "cold.first_fit": _cold_seconds("first"),
    "cold.second_fit": _cold_seconds("second"),
    "cold.first_compile": _cold_seconds("first", "compile"),
    "cold.second_compile": _cold_seconds("second", "compile"),
    "cold.second_init": _cold_seconds("second", "init"),
    "cold.second_solve": _cold_seconds("second", "solve"),
    "cold.second_runs": lambda R: _range([r["fit_s"] for r in R["cold"]["runs"]["second"]], 2),
    "cold.uncached_compile": _cold_seconds("uncached", "compile"),
    "cold.defaults_compile": _cold_seconds("uncached_xla_defaults", "compile"),
    "cold.uncached_solve": _cold_seconds("uncached", "solve"),
    "cold.defaults_solve": _cold_seconds("uncached_xla_defaults", "solve"),
    "cold.iterations": lambda R: _range([r["iterations"] for r in R["cold"]["runs"]["second"]], 0),
    "cold.repeats": lambda R: str(R["cold"]["repeats"]),
    "cold.loadavg": lambda R: f"{R['cold']['machine']['loadavg_at_start'][0]:.1f}",
    "perf.check_us": lambda R: f"{_perf_checks(R)['check_us']:.1f}",
    "perf.check_call_ms": lambda R: ms(_perf_checks(R)["call_ms"]),
    "perf.check_share": lambda R: f"{100 * _perf_checks(R)['share']:.2f}",
    "film.size": lambda R: str(R["film"]["config"]["size"]),
    "film.spp": lambda R: str(R["film"]["config"]["spp"]),
    "film.noise_max": lambda R: sci(max(r["noise_rel_rmse"] for r in R["film"]["rows"])),
    "film.gaussian_box_over_modelled": lambda R: ratio(_film(R, "gaussian", "box model", 1)["rel_rmse"]
                                                        / _film(R, "gaussian", "modelled", 1)["rel_rmse"], 1),
    "film.gaussian_samples_s1": lambda R: f"{_film(R, 'gaussian', 'modelled', 1)['samples_per_fitted_pixel']:.1f}",
    "fvm.size": lambda R: str(R["fvm"]["config"]["size"]),
    "fvm.target_spp": lambda R: str(R["fvm"]["config"]["target_spp"]),
    "fvm.iterations": lambda R: str(R["fvm"]["config"]["iterations"]),
    "fvm.grad_max_rel_diff": lambda R: short(max(g["rel_diff"] for p in _fvm(R).values() for g in p["gradient_check"])),
    "fvm.ratio.diffuse": lambda R: _never(_fvm(R)["diffuse"]["ratio_rest"], lambda x: f"{x:.1f}"),
    "fvm.ratio.phong": lambda R: _never(_fvm(R)["phong"]["ratio_rest"], lambda x: f"{x:.1f}"),
    "fvm.warm_ratio.diffuse": lambda R: _never(_fvm(R)["diffuse"]["warm_ratio_rest"], lambda x: f"{x:.1f}"),
    "fvm.warm_ratio.phong": lambda R: _never(_fvm(R)["phong"]["warm_ratio_rest"], lambda x: f"{x:.1f}"),
    "fvm.hold10_ratio.diffuse": lambda R: _never(_fvm(R)["diffuse"]["ratio_hold10"], lambda x: f"{x:.1f}"),
    "fvm.hold10_ratio.phong": lambda R: _never(_fvm(R)["phong"]["ratio_hold10"], lambda x: f"{x:.1f}"),
    "fvm.compile_share": lambda R: _range([100 * r["seconds"]["compile"] / r["total_s"]
                                           for p in _fvm(R).values() for r in p["diffshade"]], 0),
    "fvm.loadavg": _fit_load,
    "fvm.wall_s": lambda R: f"{R['fvm']['wall_s']:.0f}",
    "facc.f64_self_max": lambda R: sci(max(r["max_rel_error"] for r in _facc(R, "diffshade", "float64"))),
    "facc.f32_self_max": lambda R: sci(max(r["max_rel_error"] for r in _facc(R, "diffshade", "float32"))),
    "facc.mitsuba_f64_range": lambda R: " to ".join(sci(f(r["max_rel_error"] for r in _facc(R, "mitsuba", "float64")))
                                                    for f in (min, max)),
    "facc.mitsuba_spp": lambda R: str(R["facc"]["config"]["mitsuba_spp"]),
    "facc.wall_s": lambda R: f"{R['facc']['wall_s']:.0f}",
    # agreement with Mitsuba (docs/mitsuba.md)
    "agree.size": lambda R: str(R["agree"]["settings"]["SIZE"]),
    "agree.spp": lambda R: str(R["agree"]["settings"]["SPP"]),
    "agree.area_spp": lambda R: str(R["agree"]["settings"]["AREA_SPP"]),
    "agree.area_samples": lambda R: str(R["agree"]["settings"]["AREA_SAMPLES"]),
    "agree.cases": lambda R: str(len(R["agree"]["cases"])),
    "agree.passed": lambda R: str(sum(bool(c["passed"]) for c in R["agree"]["cases"])),
    "agree.rmse_over_noise_max": lambda R: f"{max(_rmse_over_noise(R)):.1f}",
    "agree.integration_spp": lambda R: str(R["agree"]["pixel_integration"]["mitsuba_spp"]),
    "agree.ss1_rel_rmse": lambda R: f"{_integration(R, 1):.1%}",
    "agree.ss2_rel_rmse": lambda R: f"{_integration(R, 2):.2%}",
    "agree.ss4_rel_rmse": lambda R: f"{_integration(R, 4):.2%}",
    # radiosity, at the sweep's 4000-patch row
    "rad.size": lambda R: str(R["rad"]["config"]["size"]),
    "rad.spp": lambda R: str(R["rad"]["config"]["spp"]),
    "rad.hr_leaves_20000": lambda R: f"{_rad_hr(R, 20000)['leaves']:,}",
    "rad.hr_links_20000": lambda R: f"{_rad_hr(R, 20000)['links'] / 1e6:.2f} M",
    "rad.hr_total_s_20000": lambda R: f"{_rad_hr(R, 20000)['total_s']:.0f}",
    "rad.hr_wall_20000": lambda R: f"{_rad_hr(R, 20000)['gather']['wall_max']:.1%}",
    "rad.hr_box_20000": lambda R: f"{_rad_hr(R, 20000)['gather']['box_max']:.1%}",
    "rad.hr_rmse_20000": lambda R: f"{_rad_hr(R, 20000)['gather']['rel_rmse']:.1%}",
    "rad.hr_leaves_2500": lambda R: f"{_rad_hr(R, 2500)['leaves']:,}",
    "rad.hr_total_s_2500": lambda R: f"{_rad_hr(R, 2500)['total_s']:.1f}",
    "rad.hr_wall_2500": lambda R: f"{_rad_hr(R, 2500)['gather']['wall_max']:.1%}",
    "rad.hr_box_2500": lambda R: f"{_rad_hr(R, 2500)['gather']['box_max']:.1%}",
    "rad.hr_rmse_2500": lambda R: f"{_rad_hr(R, 2500)['gather']['rel_rmse']:.1%}",
    "rad.hr_wall_eps1e-3": lambda R: f"{_rad_hr(R, 20000, 1e-3)['gather']['wall_max']:.1%}",
    "rad.hr_total_s_eps1e-3": lambda R: f"{_rad_hr(R, 20000, 1e-3)['total_s']:.0f}",
    "rad.patches_4000": lambda R: str(_rad_row(R, 4000)["patches"]),
    "rad.wall_max_4000": lambda R: f"{_rad_row(R, 4000)['gouraud']['wall_max']:.1%}",
    "rad.box_max_4000": lambda R: f"{_rad_row(R, 4000)['gouraud']['box_max']:.1%}",
    "rad.total_s_4000": lambda R: f"{_rad_row(R, 4000)['total_s']:.0f}",
    "rad.form_factors_s_4000": lambda R: f"{_rad_row(R, 4000)['form_factors_s']:.0f}",
    "rad.visibility_s_4000": lambda R: f"{_rad_row(R, 4000)['visibility_s']:.0f}",
    "rad.solve_s_4000": lambda R: f"{_rad_row(R, 4000)['solve_warm_s']:.1f}",
    "rad.patches_5000": lambda R: str(_rad_row(R, 5000)["patches"]),
    "rad.total_s_5000": lambda R: f"{_rad_row(R, 5000)['total_s']:.0f}",
    "rad.first_within_3pct": lambda R: str(min(r["patches"] for r in R["rad"]["count"] if r["gouraud"]["wall_max"] < 0.03)),
    "rad.shots_per_patch": lambda R: f"{max(r['iterations'] / r['patches'] for r in R['rad']['solvers'] if r['method'] == 'progressive'):.0f}",
    "rad.max_diff_vs_lu": lambda R: short(max(r.get("b_rel_diff") or 0.0 for r in R["rad"]["solvers"])),
    "rad.lu_exponent": lambda R: f"{R['rad']['analysis']['power_laws']['solve_direct']['exponent']:.1f}",
    "rad.iterative_exponents": lambda R: _range([v["exponent"] for k, v in R["rad"]["analysis"]["power_laws"].items()
                                                 if k.startswith("solve_") and k != "solve_direct"], 1),
    "rad.minutes": lambda R: f"{R['rad']['total_seconds'] / 60:.1f}",
    # the final gather at the default count (1000 patches)
    "rad.patches_1000": lambda R: str(_rad_default(R, 1000)["patches"]),
    "rad.gather_wall_1000": _rad_default_value("gather.wall_max", ".1%", count=1000),
    "rad.gather_rmse_1000": _rad_default_value("gather.rel_rmse", ".1%", count=1000),
    "rad.gather_box_1000": _rad_default_value("gather.box_max", ".1%", count=1000),
    "rad.gouraud_wall_1000": _rad_default_value("gouraud.wall_max", ".1%", count=1000),
    "rad.gouraud_rmse_1000": _rad_default_value("gouraud.rel_rmse", ".1%", count=1000),
    "rad.total_s_1000": _rad_default_value("total_s", ".1f", count=1000),
    "rad.gather_wall_4000": _rad_default_value("gather.wall_max", ".1%", count=4000),
    "rad.gather_rmse_4000": _rad_default_value("gather.rel_rmse", ".1%", count=4000),
    "rad.total_s_4000_default": _rad_default_value("total_s", ".0f", count=4000),
    # the contour form factors (the former default) at the default count, with the gather
    "rad.contour_gather_wall_1000": _rad_default_value("gather.wall_max", ".1%", form_factors="contour", samples=4),
    "rad.contour_gather_rmse_1000": _rad_default_value("gather.rel_rmse", ".1%", form_factors="contour", samples=4),
    "rad.contour1_gather_wall_1000": _rad_default_value("gather.wall_max", ".1%", form_factors="contour", samples=1),
    "rad.contour_total_s_1000": _rad_default_value("total_s", ".1f", form_factors="contour", samples=4),
    "rad.contour_gather_box_1000": _rad_default_value("gather.box_max", ".1%", form_factors="contour", samples=4),
    "rad.segments_gather_wall_1000": _rad_default_value("gather.wall_max", ".1%", form_factors="contour", samples=4,
                                                        segments=True),
    "rad.segments_gather_box_1000": _rad_default_value("gather.box_max", ".1%", form_factors="contour", samples=4,
                                                       segments=True),
    "rad.segments_total_s_1000": _rad_default_value("total_s", ".1f", form_factors="contour", samples=4,
                                                    segments=True),
    "rad.hemicube_64_gather_wall_1000": _rad_default_value("gather.wall_max", ".1%", resolution=64),
    "rad.hemicube_16_gather_wall_1000": _rad_default_value("gather.wall_max", ".1%", resolution=16),
    # mitsuba-tutorials' cbox.xml layout at the defaults
    "rad.cbox_wall": lambda R: f"{R['rad']['cbox']['wall_max']:.2%}",
    "rad.cbox_rmse": lambda R: f"{R['rad']['cbox']['rel_rmse']:.1%}",
    "rad.cbox_noise_rmse": lambda R: f"{R['rad']['cbox']['reference']['noise_rel_rmse']:.1%}",
    "rad.cbox_first_s": lambda R: f"{R['rad']['cbox']['first_s']:.1f}",
    "rad.cbox_second_s": lambda R: f"{R['rad']['cbox']['second_s']:.1f}",
    "default.cases": lambda R: str(R["default"]["summary"]["cases"]),
    "default.within": lambda R: str(R["default"]["summary"]["within_bound"]),
    "default.worst": lambda R: _pct(R["default"]["summary"]["worst_default"]),
    "default.worst_one_sample": lambda R: _pct(R["default"]["summary"]["worst_one_sample"]),
    "default.noise_max": lambda R: _pct(R["default"]["summary"]["noise_max"]),
    "default.threshold": lambda R: f"{R['default']['config']['edge_threshold']:g}",
    "rtol.cases": lambda R: str(R["rtol"]["summary"]["cases"]),
    "rtol.judged": lambda R: str(R["rtol"]["summary"]["judged"]),
    "rtol.unreachable": lambda R: str(R["rtol"]["summary"]["unreachable"]),
    "rtol.unreachable_warned": lambda R: str(R["rtol"]["summary"]["unreachable_warned"]),
    "rtol.within_share": lambda R: f"{R['rtol']['summary']['within_share']:.0%}",
    "rtol.cost_within_2x_share": lambda R: f"{R['rtol']['summary']['cost_within_2x_share']:.0%}",
    "rtol.cost_ratio_max": lambda R: f"{R['rtol']['summary']['cost_ratio_max']:.1f}",
    "rtol.width": lambda R: str(R["rtol"]["config"]["width"]),
    "acc.level5_phong_rel_rmse": lambda R: short(_tess(R["acc"], "icosphere", "phong", 50.0, _default_level(R["acc"]))[0]["rel_rmse"]),
}


# ----------------------------------------------------------------------------------


class Results(dict):
    """The results by ``FILES`` key, each JSON read when a marker first asks for it.

    A document can then quote a result that only some checkouts have run, and a
    missing one is an error naming the file and the script that writes it.
    """

    def __init__(self, results_dir: Path):
        super().__init__()
        self.dir = results_dir

    def __missing__(self, key):
        path = self.dir / FILES[key]
        if not path.exists():
            raise SystemExit(f"report.py: {path} is missing; run benchmarks/{path.stem}.py (make bench)")
        self[key] = json.loads(path.read_text())
        return self[key]


def load(results_dir: Path) -> Results:
    return Results(results_dir)


def render(text: str, R: dict, where: str = "the document") -> str:
    """``text`` with every marked table and value regenerated from ``R``."""
    unknown = [m["name"] for m in TABLE_RE.finditer(text) if m["name"] not in TABLES]
    unknown += [m["name"] for m in VALUE_RE.finditer(text) if m["name"] not in VALUES]
    if unknown:
        raise SystemExit(f"report.py: {where}: unknown marker name(s) {unknown}; known tables {sorted(TABLES)}, "
                         f"values {sorted(VALUES)}")
    if len(OPEN_TABLE_RE.findall(text)) != len(TABLE_RE.findall(text)):
        raise SystemExit(f"report.py: {where}: a '<!-- table:NAME -->' marker has no matching '<!-- /table -->'")
    if len(OPEN_VALUE_RE.findall(text)) != len(VALUE_RE.findall(text)):
        raise SystemExit(f"report.py: {where}: a '<!-- value:NAME -->' marker has no matching '<!-- /value -->' "
                         "on its line")

    def make(kind, name, fn):
        try:
            return fn(R)
        except (KeyError, IndexError, TypeError, ValueError, ZeroDivisionError) as e:
            raise SystemExit(f"report.py: {where}: cannot make {kind} {name!r} from the results: "
                             f"{type(e).__name__}: {e}") from e

    text = TABLE_RE.sub(lambda m: f"{m[1]}\n{make('table', m['name'], TABLES[m['name']])}\n\n{m[4]}", text)
    return VALUE_RE.sub(lambda m: f"{m[1]}{make('value', m['name'], VALUES[m['name']])}{m[4]}", text)


def _label(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix() if path.is_relative_to(root) else str(path)


def check_docs(docs, R, root: Path) -> list[str]:
    """The documents (labels) whose markers are out of date with ``R``; a diff of each is printed."""
    out = []
    for doc in docs:
        old = doc.read_text()
        new = render(old, R, _label(doc, root))
        if new != old:
            sys.stdout.writelines(difflib.unified_diff(old.splitlines(True), new.splitlines(True), _label(doc, root),
                                                       "regenerated", n=1))
            out.append(_label(doc, root))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true",
                      help="do not write; exit 1 if a result is stale (its measured sources changed) or a doc out of date")
    mode.add_argument("--check-docs", action="store_true", help="do not write; exit 1 only if a doc is out of date")
    ap.add_argument("--results", type=Path, default=None, help="folder of the JSON results (ROOT/benchmarks/results)")
    ap.add_argument("--doc", type=Path, action="append", default=None,
                    help="a markdown file to regenerate (repeatable; default README.md and docs/*.md)")
    ap.add_argument("--root", type=Path, default=ROOT, help="the checkout whose sources the results measure")
    args = ap.parse_args(argv)
    root = args.root.resolve()
    results = args.results or root / "benchmarks" / "results"
    docs = args.doc or default_docs(root)

    R = load(results)
    if args.check or args.check_docs:
        failed = False
        stale = stale_results(root, results) if args.check else {}
        if stale:
            failed = True
            print(f"report.py: {len(stale)} stale result(s) in {_label(results, root)}: "
                  "rerun each benchmark named, then python benchmarks/report.py", file=sys.stderr)
            for name, why in stale.items():
                print(f"  {name}: {why}", file=sys.stderr)
        outdated = check_docs(docs, R, root)
        if outdated:
            failed = True
            print(f"report.py: out of date with {_label(results, root)}: {', '.join(outdated)}; "
                  "run python benchmarks/report.py", file=sys.stderr)
        if not failed:
            what = "results current and " if args.check else ""
            print(f"{what}{len(docs)} documents up to date with {_label(results, root)}")
        return 1 if failed else 0

    used = set()
    for doc in docs:
        old = doc.read_text()
        new = render(old, R, _label(doc, root))
        used |= {m["name"] for m in TABLE_RE.finditer(new)}
        if new != old:
            doc.write_text(new)
            print(f"updated {_label(doc, root)}")
    unused = sorted(set(TABLES) - used)
    if unused and args.doc is None:
        print(f"note: tables placed in no document: {unused}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
