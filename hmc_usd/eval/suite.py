"""Run methods × test sets, aggregate PMD tables (the paper's Table 1 shape), report.

Sets:

* ``real`` — :mod:`hmc_usd.eval.real` on ``DATA/real``.
* ``real-height`` — its ret. tasks with the older ground truth whose root
  travel scales by total height instead of hip height (for comparison).
* ``human``, ``stylized``, ``rest-pose``, ``rigid``, ``remesh`` (or any name) — a test-case
  directory (:mod:`hmc_usd.eval.cases`) given with ``--cases``, else ``DATA/eval/<set>/cases.json``,
  else ``<repo>/.cache/testsets/<set>/cases.json`` (``hmc-usd data export-testset``).

Besides PMD and jitter, every task gets the target's piece strain and, where the case has
joint facts (the rest-pose / rigid / remesh sets), the arm-bone direction error
(:func:`add_shape_metrics`, :mod:`hmc_usd.eval.metrics`).

``DATA`` is ``$HMC_SHARED_DATA`` or the first ``shared/data`` found next to
the working directory or the repository.  Sets that are absent are skipped
with a note.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np

from .tasks import KINDS

DEFAULT_METHODS = ("hmc", "nn-transfer", "rest-pose")
DEFAULT_SETS = ("real", "human", "stylized")
#: Sets that re-score another set's tasks under a different ground-truth convention.
COMPARISON_SETS = ("real-height",)
KIND_LABEL = {"ret": "ret.", "rec": "rec.", "cyc": "cyc."}


def default_data_root() -> Path | None:
    """``$HMC_SHARED_DATA``, else ``../shared/data`` from the cwd or the repository."""
    env = os.environ.get("HMC_SHARED_DATA")
    if env:
        return Path(env)
    here = Path(__file__).resolve()
    for base in [Path.cwd(), *Path.cwd().parents, *here.parents]:
        cand = base / "shared" / "data"
        if cand.is_dir():
            return cand
    return None


def default_testset_root() -> Path:
    """``<repo>/.cache/testsets`` (where ``hmc-usd data export-testset`` writes by default)."""
    return Path(__file__).resolve().parents[2] / ".cache" / "testsets"


def collect_tasks(sets, data_root=None, case_dirs=(), kinds=KINDS, frames=None):
    """Build the tasks of the named sets.

    Parameters
    ----------
    sets : iterable of str
    data_root : Path, optional
        Default :func:`default_data_root`.
    case_dirs : iterable of Path
        Extra test-case directories (their manifest names the set).
    kinds : which tasks to keep.
    frames : optional ``--frames`` selection for the real set.

    Returns
    -------
    (tasks, notes) : list[Task], list[str] (why a set was skipped)
    """
    from .cases import MANIFEST, case_tasks
    from .real import real_tasks

    data_root = Path(data_root) if data_root else default_data_root()
    tasks, notes = [], []
    for d in case_dirs:
        tasks += [t for t in case_tasks(Path(d)) if t.kind in kinds]
    from_dirs = {t.set for t in tasks}
    for s in sets:
        if s in from_dirs:
            continue  # given explicitly with --cases
        if s in ("real", "real-height"):
            opts = dict(kinds=kinds, frames=frames) if s == "real" else dict(
                kinds=[k for k in kinds if k == "ret"], frames=frames, root_scale="height", set_name=s)
            found = real_tasks(data_root, **opts) if data_root else []
            if not found and not opts["kinds"]:
                notes.append(f"set '{s}' skipped: it has only ret. tasks")
            elif not found:
                notes.append(f"set '{s}' skipped: no characters under {data_root and data_root / 'real'}")
            tasks += found
            continue
        d = data_root / "eval" / s if data_root else None
        if d is None or not (d / MANIFEST).is_file():
            exported = default_testset_root() / s
            if (exported / MANIFEST).is_file():
                d = exported
            else:
                notes.append(f"set '{s}' skipped: no {MANIFEST} at {d} or {exported}")
                continue
        tasks += [t for t in case_tasks(d, set_name=s) if t.kind in kinds]
    return tasks, notes


def parse_method_spec(spec: str) -> tuple[str, dict]:
    """``"NAME"`` or ``"NAME:key=value:key=value"`` → (name, constructor options).

    Values are parsed as JSON when they can be (``levels=0``, ``refine=false``,
    ``weights="a.pt"``), else kept as strings; e.g. ``hmc:levels=0`` for the
    single-level model.  The whole spec is the row label in tables.
    """
    from ..api import option_value

    name, *pairs = str(spec).split(":")
    options = {}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"method spec {spec!r}: expected key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        options[key.strip()] = option_value(value)
    return name.strip(), options


def _method_available(spec: str) -> str | None:
    """None when the method ``spec`` can be built, else the reason."""
    from ..methods import get_method

    try:
        name, options = parse_method_spec(spec)
        get_method(name, **options)
    except Exception as exc:  # a missing module, missing weights, unknown name
        return f"{type(exc).__name__}: {exc}".splitlines()[0]
    return None


def run_suite(methods, tasks, progress=None, keep_arrays=False):
    """Evaluate every method on every task.

    Parameters
    ----------
    methods : iterable of str
        Method specs (:func:`parse_method_spec`), e.g. ``"nn-transfer"``, ``"hmc:levels=0"``.
    tasks : list[Task]
    progress : callable(str), optional
        Called with a one-line message per finished run.
    keep_arrays : bool
        Keep ``_pred``/``_gt``/``_rest`` arrays in the records (for figures).

    Returns
    -------
    (records, notes) : list[dict], list[str]
    """
    records, notes, gt_cache, extra_cache = [], [], {}, {}
    for m in methods:
        why = _method_available(m)
        if why:
            notes.append(f"method '{m}' skipped: {why}")
            continue
        name, options = parse_method_spec(m)
        for t in tasks:
            try:
                r = t.evaluate(name, options, gt_cache=gt_cache)
                r["method"] = m
            except Exception as exc:
                notes.append(f"{m} on {t.set}/{t.kind} {t.name} failed: {type(exc).__name__}: {exc}")
                continue
            try:
                add_shape_metrics(t, r, extra_cache)
            except Exception as exc:
                notes.append(f"{m} on {t.set}/{t.kind} {t.name}: piece strain / arm error failed: "
                             f"{type(exc).__name__}: {exc}")
            if not keep_arrays:
                r = {k: v for k, v in r.items() if not k.startswith("_")}
            records.append(r)
            if progress:
                progress(f"{m:>12} {t.set}/{KIND_LABEL[t.kind]} {t.name}: PMD {100 * r['pmd']:.3f}e-2 "
                         f"({r['frames']} frames, {r['seconds']:.2f} s)")
    return records, notes


#: Record keys of the shape metrics (fractions for strain, degrees for the arm error).
SHAPE_KEYS = ("piece_strain", "piece_strain_p95", "arm_error_median_deg", "arm_error_p95_deg",
              "gt_piece_strain", "gt_piece_strain_p95", "gt_arm_error_median_deg", "gt_arm_error_p95_deg",
              "gt_joint_regressor_error_deg")


def _facts(path: str, cache: dict) -> dict:
    if path not in cache:
        with np.load(path) as z:
            cache[path] = {k: z[k] for k in z.files}
    return cache[path]


def add_shape_metrics(task, record: dict, cache: dict) -> None:
    """Add piece strain (every task) and the arm-bone direction error (tasks with joint facts) to ``record``.

    Uses the record's ``_pred``, ``_gt``, ``_rest``, ``_faces``; the ground truth's own values
    (``gt_*``, the floor: 0 strain on rigid characters, ~0° arm error) are computed once per task.
    Keeps the per-piece strains and per-frame angles (``piece_strains``, ``arm_angles_deg`` (T, 2) and
    their ``gt_`` twins; lists in the JSON) so set-level percentiles pool every piece / frame, also
    after ``scripts/merge_eval.py``.
    """
    from .metrics import angle_summary, arm_direction_errors, piece_strains, regress_joints, strain_summary

    rest, faces = record["_rest"], record["_faces"]
    ps = piece_strains(record["_pred"], rest, faces)
    s = strain_summary(ps)
    record["piece_strain"], record["piece_strain_p95"], record["piece_strains"] = s["mean"], s["p95"], ps
    key = ("gt", task.set, task.kind, task.name)
    if key not in cache:
        g = {"gt_piece_strains": piece_strains(record["_gt"], rest, faces)}
        gs = strain_summary(g["gt_piece_strains"])
        g["gt_piece_strain"], g["gt_piece_strain_p95"] = gs["mean"], gs["p95"]
        cache[key] = g
    record.update(cache[key])
    path = task.info.get("joints") if task.info else None
    if not path:
        return
    z = _facts(path, cache)
    tkey = task.info["joints_target"]
    times = np.asarray(record.get("_times", z["times"][: len(record["_pred"])]), np.float64)
    idx = np.clip(np.searchsorted(z["times"], times), 0, len(z["times"]) - 1)
    if not np.allclose(z["times"][idx], times):
        raise ValueError(f"{path}: no joint facts at some of the result's time codes")
    src = z["source_joints"][idx]
    reg_i, reg_w = z[f"{tkey}_index"], z[f"{tkey}_weight"]
    ang = arm_direction_errors(src, regress_joints(record["_pred"], reg_i, reg_w))
    a = angle_summary(ang)
    record["arm_error_median_deg"], record["arm_error_p95_deg"], record["arm_angles_deg"] = a["median"], a["p95"], ang
    gkey = ("gt_arm", task.set, task.kind, task.name)
    if gkey not in cache:
        gj = regress_joints(record["_gt"], reg_i, reg_w)
        gang = arm_direction_errors(src, gj)
        ga = angle_summary(gang)
        check = angle_summary(arm_direction_errors(z[f"{tkey}_joints"][idx], gj))
        cache[gkey] = {"gt_arm_error_median_deg": ga["median"], "gt_arm_error_p95_deg": ga["p95"], "gt_arm_angles_deg": gang,
                       "gt_joint_regressor_error_deg": check["median"]}
    record.update(cache[gkey])


def _pooled(recs, arr_key, fn, fallback_key):
    """``fn`` over the concatenated per-task arrays, else the mean of the per-task ``fallback_key``."""
    arrays = [np.ravel(r[arr_key]) for r in recs if arr_key in r]
    if arrays and len(arrays) == len(recs):
        a = np.concatenate(arrays)
        return float(fn(a)) if a.size else float("nan")
    vals = [r[fallback_key] for r in recs if isinstance(r.get(fallback_key), (int, float))
            and r[fallback_key] is not None and np.isfinite(r[fallback_key])]
    return float(np.mean(vals)) if vals else float("nan")


def shape_aggregate(recs) -> dict:
    """Set-level shape metrics of the records of one (method, set, kind): pieces / frames pooled over tasks.

    ``piece_strain`` = mean over every piece of every task, ``piece_strain_p95`` its 95th percentile;
    ``arm_error_median_deg`` / ``_p95_deg`` over every frame and arm; ``gt_*`` the same for the ground truth.
    Records without the arrays (older JSON) average the per-task values instead.
    """
    out = {}
    p95 = lambda a: np.percentile(a, 95)  # noqa: E731
    if any("piece_strain" in r for r in recs):
        rs = [r for r in recs if "piece_strain" in r]
        out["piece_strain"] = _pooled(rs, "piece_strains", np.mean, "piece_strain")
        out["piece_strain_p95"] = _pooled(rs, "piece_strains", p95, "piece_strain_p95")
        out["gt_piece_strain"] = _pooled(rs, "gt_piece_strains", np.mean, "gt_piece_strain")
        out["gt_piece_strain_p95"] = _pooled(rs, "gt_piece_strains", p95, "gt_piece_strain_p95")
    ra = [r for r in recs if "arm_error_median_deg" in r]
    if ra:
        out["arm_error_median_deg"] = _pooled(ra, "arm_angles_deg", np.median, "arm_error_median_deg")
        out["arm_error_p95_deg"] = _pooled(ra, "arm_angles_deg", p95, "arm_error_p95_deg")
        out["gt_arm_error_median_deg"] = _pooled(ra, "gt_arm_angles_deg", np.median, "gt_arm_error_median_deg")
        out["gt_arm_error_p95_deg"] = _pooled(ra, "gt_arm_angles_deg", p95, "gt_arm_error_p95_deg")
    return out


def aggregate(records) -> dict:
    """Mean PMD (and jitter ratio) per method per (set, kind).

    Returns
    -------
    dict: ``{method: {"<set>/<kind>": {"pmd": float, "n": int}, "jitter_ratio": float}}``
    (PMD as a fraction of height; tables multiply by 100).
    """
    out = {}
    for r in records:
        cell = out.setdefault(r["method"], {}).setdefault(f"{r['set']}/{r['kind']}", {"pmds": []})
        cell["pmds"].append(r["pmd"])
    for m, cells in out.items():
        for key, cell in cells.items():
            cell["pmd"] = float(np.mean(cell["pmds"]))
            cell["n"] = len(cell.pop("pmds"))
            cell.update(shape_aggregate([r for r in records if r["method"] == m and f"{r['set']}/{r['kind']}" == key]))
        # Comparison sets re-score the same predictions against another ground truth: count them once.
        ratios = [r["jitter_ratio"] for r in records if r["method"] == m and r["kind"] == "ret"
                  and r["set"] not in COMPARISON_SETS and np.isfinite(r["jitter_ratio"])]
        if not ratios:
            ratios = [r["jitter_ratio"] for r in records if r["method"] == m and np.isfinite(r["jitter_ratio"])]
        # Geometric mean: ratios multiply, and one near-static ground truth should not dominate.
        cells["jitter_ratio"] = float(np.exp(np.mean(np.log(np.maximum(ratios, 1e-12))))) if ratios else float("nan")
    return out


def _columns(records):
    sets = []
    for r in records:
        if r["set"] not in sets:
            sets.append(r["set"])
    present = {(r["set"], r["kind"]) for r in records}
    return [(s, k) for s in sets for k in KINDS if (s, k) in present]


def _fmt(x, digits=2):
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def markdown_table(records, methods=None) -> str:
    """PMD ×10⁻² table: rows methods, columns set × task, plus the jitter ratio (pred / GT)."""
    agg = aggregate(records)
    cols = _columns(records)
    methods = [m for m in (methods or agg) if m in agg]
    head = "| method | " + " | ".join(f"{s} {KIND_LABEL[k]}" for s, k in cols) + " | jitter ratio |"
    sep = "|---|" + "---:|" * (len(cols) + 1)
    lines = [head, sep]
    for m in methods:
        cells = [_fmt(100 * agg[m][f"{s}/{k}"]["pmd"]) if f"{s}/{k}" in agg[m] else "–" for s, k in cols]
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {_fmt(agg[m]['jitter_ratio'])} |")
    return "\n".join(lines)


def shape_table(records, methods=None, kind: str = "ret") -> str:
    """Piece strain (% mean / p95 over pieces) and arm-bone direction error (° median / p95) per set,
    one row per method plus the ground truth's own values; empty when no record has them."""
    methods = _methods(records, methods)
    sets = [s for s, k in _columns(records) if k == kind]
    agg = aggregate(records)
    strain_sets = [s for s in sets if any("piece_strain" in agg[m].get(f"{s}/{kind}", {}) for m in methods)]
    arm_sets = [s for s in sets if any("arm_error_median_deg" in agg[m].get(f"{s}/{kind}", {}) for m in methods)]
    if not strain_sets and not arm_sets:
        return ""
    head = ["method"] + [f"{s} strain %" for s in strain_sets] + [f"{s} arm °" for s in arm_sets]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]

    def row(label, get):
        cells = []
        for s in strain_sets:
            c = get(s)
            cells.append(f"{_fmt(100 * c.get(pre + 'piece_strain', float('nan')))} / "
                         f"{_fmt(100 * c.get(pre + 'piece_strain_p95', float('nan')))}" if c else "–")
        for s in arm_sets:
            c = get(s)
            cells.append(f"{_fmt(c.get(pre + 'arm_error_median_deg', float('nan')), 1)} / "
                         f"{_fmt(c.get(pre + 'arm_error_p95_deg', float('nan')), 1)}"
                         if c and (pre + "arm_error_median_deg") in c else "–")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    pre = ""
    for m in methods:
        row(m, lambda s, m=m: agg[m].get(f"{s}/{kind}", {}))
    pre = "gt_"
    first = methods[0] if methods else None
    if first:
        row("ground truth", lambda s: agg[first].get(f"{s}/{kind}", {}))
    return "\n".join(lines)


def task_table(records, methods=None) -> str:
    """One row per task (set, kind, case), one PMD ×10⁻² column per method; the row's best in bold."""
    methods = _methods(records, methods)
    rows = _by_task(records)
    lines = ["| set | task | case | frames × vertices | " + " | ".join(methods) + " |",
             "|---|---|---|---:|" + "---:|" * len(methods)]
    for key in sorted(rows, key=lambda k: (k[0], KINDS.index(k[1]), k[2])):
        cells = rows[key]
        shown = [m for m in methods if m in cells]
        # ties are judged on the printed value, so equal-looking cells are all bold or none
        best = min((f"{100 * cells[m]['pmd']:.3f}" for m in shown), key=float, default=None)
        shape = next(iter(cells.values()))
        vals = []
        for m in methods:
            if m not in cells:
                vals.append("–")
                continue
            v = f"{100 * cells[m]['pmd']:.3f}"
            vals.append(f"**{v}**" if v == best and len(shown) > 1 else v)
        lines.append(f"| {key[0]} | {KIND_LABEL[key[1]]} | {key[2]} | {shape['frames']} × {shape['vertices']} | "
                     + " | ".join(vals) + " |")
    return "\n".join(lines)


def paired_ratios(records, base: str, other: str, kind: str = "ret") -> dict:
    """``base`` against ``other`` on the tasks both ran: ``{set: (mean_base / mean_other, wins, n)}``.

    wins counts the tasks where ``base`` has the strictly lower PMD (ties count as losses); the
    ratio is of the set means (as the summary table), so < 1 means ``base`` is better.
    """
    by = {}
    for (set_name, k, _), cells in _by_task(records).items():
        if k == kind and base in cells and other in cells:
            by.setdefault(set_name, []).append((cells[base]["pmd"], cells[other]["pmd"]))
    out = {}
    for set_name, pairs in by.items():
        a, b = np.array(pairs).T
        out[set_name] = (float(a.mean() / b.mean()), int((a < b).sum()), len(pairs))
    return out


def paired_table(records, methods=None, kind: str = "ret") -> str:
    """The first method against each other one: ratio of mean PMDs per set (wins / tasks)."""
    methods = _methods(records, methods)
    if len(methods) < 2:
        return ""
    base = methods[0]
    sets = [s for s, k in _columns(records) if k == kind]
    lines = [f"| {base} {KIND_LABEL[kind]} vs | " + " | ".join(sets) + " |", "|---|" + "---:|" * len(sets)]
    for m in methods[1:]:
        pr = paired_ratios(records, base, m, kind)
        cells = [f"{pr[s][0]:.2f}× ({pr[s][1]}/{pr[s][2]})" if s in pr else "–" for s in sets]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _methods(records, methods=None) -> list:
    """``methods`` (default: every method, in record order) that have records."""
    present = dict.fromkeys(r["method"] for r in records)
    return [m for m in (methods or present) if m in present]


def _by_task(records) -> dict:
    """``{(set, kind, name): {method: record}}``; a task name must be unique within its set and kind."""
    rows = {}
    for r in records:
        cells = rows.setdefault((r["set"], r["kind"], r["name"]), {})
        if r["method"] in cells:
            raise ValueError(f"two {r['set']} {r['kind']} tasks named {r['name']!r} for {r['method']}: names must be unique")
        cells[r["method"]] = r
    return rows


def machine() -> str:
    """One line describing this machine (CPU model, cores, OS, Python)."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{cpu}, {cores} cores, {platform.system()} {platform.release()}, Python {platform.python_version()}"


def to_json(records, notes, command: str | None = None) -> dict:
    """The JSON report: per-task records, aggregated table, notes and provenance."""
    clean = [{k: (np.round(np.asarray(v, np.float64), 6).tolist() if isinstance(v, np.ndarray) else v)
              for k, v in r.items() if not k.startswith("_")} for r in records]
    for r in clean:
        for k in ("pmd", "jitter_ratio", "height", *SHAPE_KEYS):
            if isinstance(r.get(k), float) and math.isnan(r[k]):
                r[k] = None
    agg = aggregate(records)
    for cells in agg.values():
        if isinstance(cells.get("jitter_ratio"), float) and math.isnan(cells["jitter_ratio"]):
            cells["jitter_ratio"] = None
        for cell in cells.values():
            if isinstance(cell, dict):
                for k, v in cell.items():
                    if isinstance(v, float) and math.isnan(v):
                        cell[k] = None
    return {
        "metric": "PMD: mean over frames and target vertices of |pred - gt|_2 / target height (fraction; x100 in tables)",
        "records": clean,
        "table": agg,
        "notes": list(notes),
        "command": command,
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def quality_section(records, notes, command: str, methods=None, figure=None, legend=()) -> str:
    """The ``## Quality`` section of BENCHMARKS.md (ends with a newline); ``legend``: lines about the rows."""
    parts = [
        "## Quality",
        "",
        "PMD ×10⁻² (mean over frames and target vertices of ‖pred − GT‖₂, target height = 1; lower is better). "
        "ret. = S → T against ground truth, rec. = S → S (own rest mesh as target), cyc. = S → T → S. "
        "Jitter ratio = mean second time difference of the vertices relative to the ground truth's "
        "(1 = as smooth as the truth; geometric mean over ret. tasks).",
        "",
        markdown_table(records, methods),
        "",
    ]
    paired = paired_table(records, methods)
    if paired:
        parts += [
            f"Paired ret. comparison: the first method's mean PMD over the other's on the same tasks, "
            f"per set (< 1: the first is better), with the tasks where its PMD is strictly lower:",
            "",
            paired,
            "",
        ]
    shapes = shape_table(records, methods)
    if shapes:
        parts += [
            "Shape (ret.): piece strain = per welded connected piece of the target, the RMS relative change of "
            "its edge lengths against the rest, averaged over frames; % mean / 95th percentile over the pieces of "
            "all tasks (a rigid piece moved rigidly: 0). Arm = angle between the source's and the result's upper-arm "
            "directions (shoulder → elbow), each through its own joints (the result's regressed from its vertices); "
            "° median / 95th percentile over frames and both arms. \"ground truth\" is the ground truth's own value "
            "(the floor).",
            "",
            shapes,
            "",
        ]
    parts += [
        "Per task (PMD ×10⁻²; best of each row in bold; seconds per task are in the JSON):",
        "",
        task_table(records, methods),
        "",
        "Real-set ground truth for ret. (CesiumMan ↔ RiggedFigure) is the target's own skeleton posed by "
        "world-space rotation transfer relative to the bind pose, skinned with its own weights: "
        "good to about 2 % of height, so ret. PMDs below ~2 ×10⁻² there are within the ground truth's own error. "
        "Its root travel is scaled by the hip-height ratio, as in the training data and the human / stylized "
        "ground truth; `real-height` is the same ret. tasks with the older total-height scaling.",
        "",

    ]
    parts += [*(line for item in legend for line in (item, ""))]
    if figure:
        parts += [f"Figure: `{figure}` (a few frames of one task, ground truth vs each method, "
                  "vertices coloured by error / height).", ""]
    if notes:
        parts += ["Notes:", ""] + [f"- {n}" for n in notes] + [""]
    parts += [
        f"Reproduce: `{command}`",
        "",
        f"Machine: {machine()}; measured {time.strftime('%Y-%m-%d')}.",
        "",
    ]
    return "\n".join(parts)


def update_benchmarks(path, section: str) -> None:
    """Replace (or append) the ``## Quality`` section of a markdown file, keeping the rest."""
    from .report import replace_section

    replace_section(path, "Quality", section)


def write_json(path, report: dict) -> None:
    Path(path).write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
