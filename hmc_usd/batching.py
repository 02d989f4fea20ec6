"""Many (shot, target) retargets on Dask: the engine behind ``hmc-usd batch``.

A **jobs file** is TOML (read with the standard library's ``tomllib``)::

    # every key of [defaults] may also be set per job
    [defaults]
    method = "hmc"                 # hmc (default) | nn-transfer | rest-pose
    frames = "1:120"               # --frames syntax (1:120, 1:120x2); default: each stage's range
    output = "out/{stem}.{target}.hmc.usdc"   # default: {dir}/{stem}.{target}.hmc.usdc
    rig = false                    # also write <output stem>.rig<ext>
    shot = "out/{stem}.{target}.shot.usda"    # optional shot layer [result, stage]
    top_k = 8                      # part influences kept per vertex (1-16)
    detail = true                  # hmc only: detail transfer
    weights = "ckpt.pt"            # hmc only: a checkpoint instead of the shipped weights

    [[job]]
    stage = "shots/*.usda"         # a path or a glob, relative to the jobs file
    targets = ["/World/Tall", "/World/Child"]   # or target = "/World/Tall"
    source = "/World/Walker"       # optional: discovered when the stage has one

Each ``[[job]]`` entry expands to one job per (stage matched, target).
Relative paths (``stage``, ``output``, ``shot``, ``weights``) are relative to
the jobs file's folder; ``output`` / ``shot`` are templates of ``{stem}`` (the
stage file's name without extension), ``{target}`` (the target's name, see
:func:`target_labels`), ``{dir}`` (the stage's folder) and ``{name}`` (the
jobs-file entry's ``name`` key, default ``job<N>``).  A bad file (TOML syntax,
an unknown key, a glob matching nothing, two jobs writing one file) raises
:class:`~hmc_usd.errors.BadInputError` with one line naming the file and entry.

Running: :func:`run_jobs` first checks the plan (:func:`plan`: every output
distinct, none an input of any job or a layer its stage composes, none over the
file system's name limit, none existing without ``overwrite`` / ``resume``), then
submits Dask tasks to a ``distributed`` client (a ``LocalCluster`` by default).
A task is the jobs of one stage and source (:func:`tasks`): one ``retarget_many``,
so the stage is read and the source encoded and posed once for all its targets,
as ``hmc-usd retarget`` does with several ``--target``.  Workers keep state
between tasks: the method (torch, the weights) is built once per worker process
and :class:`~hmc_usd.methods.hmc.HMCMethod` caches each character's setup
(working mesh, hierarchy, skinning, encoding) by its rest mesh, so tasks onto
the same targets are placed on the same worker (:func:`placement`).  The client
gives each task to one live worker itself (:class:`_Farm`): a task whose worker
dies is rerun on another (or on the next to join), and every wait is bounded
(:data:`CONNECT_TIMEOUT`, :data:`WORKER_TIMEOUT`, :data:`JOB_TIMEOUT`).  A job
that fails is reported with its one-line error and the others go on.  Outputs
are written atomically and, without ``overwrite``, created exclusively (of two
runs writing one file, one writes it, the other's job fails); they record what
they were made from (``customLayerData["hmcUsd"]["inputs"]``,
:func:`hmc_usd.api.recorded_inputs`), which ``resume`` compares to skip current
outputs and redo stale ones.  A glob never matches hmc-usd's own output layers
(:func:`is_hmc_output`).  The farm operator's view: ``docs/farm.md``.

A job run here writes exactly the layers of the matching ``hmc-usd retarget``
command (:meth:`Job.command`).  ``dask.distributed`` is imported only to run
jobs (the ``batch`` extra); planning and :func:`run_job` need only the core.
"""

from __future__ import annotations

import collections
import glob
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .api import target_labels
from .errors import BadInputError, HmcError

#: Keys allowed in [defaults] and in every [[job]].
JOB_KEYS = {"method", "frames", "output", "rig", "shot", "top_k", "detail", "weights", "source"}
#: Keys allowed in a [[job]] only.
ENTRY_KEYS = {"stage", "target", "targets", "name"}
#: Default output template (relative to the stage's folder).
DEFAULT_OUTPUT = "{dir}/{stem}.{target}.hmc.usdc"
#: How to get the runtime dependency.
INSTALL_HINT = 'hmc-usd batch needs dask.distributed: pip install "hmc-usd[batch]" (or pip install "dask[distributed]")'


@dataclass(frozen=True)
class Job:
    """One (stage, target) retarget; paths absolute.

    ``options`` are the method's constructor options (``detail``, ``checkpoint``),
    as ``hmc-usd retarget`` builds them from ``--no-detail`` / ``--weights``.
    """

    stage: str
    target: str
    output: str
    source: str | None = None
    frames: str | None = None
    method: str = "hmc"
    options: tuple = ()
    rig: bool = False
    shot: str | None = None
    top_k: int = 8
    entry: str = ""  # where it came from: "jobs.toml: job 2 (name)"

    @property
    def label(self) -> str:
        return f"{Path(self.stage).name}:{self.target}"

    @property
    def method_options(self) -> dict:
        return dict(self.options)

    def outputs(self) -> list[str]:
        """Every file the job writes."""
        from .usd.write import _default_sibling

        out = [self.output]
        if self.rig:
            out.append(str(_default_sibling(Path(self.output), "rig")))
        if self.shot:
            out.append(self.shot)
            if self.rig:
                out.append(str(_default_sibling(Path(self.shot), "rig")))
        return out

    def command(self) -> list[str]:
        """The ``hmc-usd retarget`` command that writes the same layers."""
        cmd = ["hmc-usd", "retarget", self.stage, "--target", self.target, "-o", self.output]
        if self.source:
            cmd += ["--source", self.source]
        if self.frames:
            cmd += ["--frames", self.frames]
        cmd += ["--method", self.method]
        opts = self.method_options
        if "checkpoint" in opts:
            cmd += ["--weights", opts["checkpoint"]]
        if "detail" in opts:
            cmd += ["--detail" if opts["detail"] else "--no-detail"]
        if self.rig:
            cmd += ["--rig"]
        if self.shot:
            cmd += ["--shot", self.shot]
        cmd += ["--top-k", str(self.top_k)]
        return cmd


@dataclass
class JobResult:
    """What became of one job.

    status : ``"done"``, ``"skipped"`` (``resume``: the output is current) or ``"failed"``
    error : the one-line error of a failed job
    written : the files written
    seconds : wall time of the job on its worker
    worker : the Dask worker's address that ran it (None when skipped)
    """

    job: Job
    status: str
    error: str | None = None
    written: list = field(default_factory=list)
    seconds: float = 0.0
    worker: str | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["job"] = {**asdict(self.job), "options": dict(self.job.options), "label": self.job.label}
        return d


# --------------------------------------------------------------------------- the jobs file


def load_jobs(path) -> list[Job]:
    """Parse a jobs file (TOML, schema in this module's docstring) into jobs.

    Raises
    ------
    BadInputError
        One line naming the file, the entry and the problem.
    """
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise BadInputError(f"{path}: jobs file not found")
    try:
        doc = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise BadInputError(f"{path}: not a valid TOML jobs file ({exc})") from None
    except RecursionError:  # tables or arrays nested thousands deep
        raise BadInputError(f"{path}: not a valid TOML jobs file (nested too deeply)") from None
    except OSError as exc:
        raise BadInputError(f"{path}: cannot read the jobs file ({exc.strerror or exc})") from None
    unknown = set(doc) - {"defaults", "job"}
    if unknown:
        raise BadInputError(f"{path}: unknown table {sorted(unknown)[0]!r} (expected [defaults] and [[job]])")
    defaults = doc.get("defaults", {})
    if not isinstance(defaults, dict):
        raise BadInputError(f"{path}: [defaults] must be a table")
    entries = doc.get("job", [])
    if not isinstance(entries, list) or not entries:
        raise BadInputError(f"{path}: no [[job]] entries")
    return expand_entries(entries, defaults, base=path.parent, where=str(path))


def expand_entries(entries, defaults=None, *, base=".", where="jobs") -> list[Job]:
    """Jobs from ``[[job]]``-style dicts (the Python API's form of a jobs file).

    ``base``: the folder relative paths start from; ``where``: the name used in errors.
    """
    defaults = dict(defaults or {})
    bad = set(defaults) - JOB_KEYS
    if bad:
        raise BadInputError(f"{where}: [defaults]: unknown key {sorted(bad)[0]!r}")
    base = Path(base)
    jobs, seen = [], {}
    for n, entry in enumerate(entries, 1):
        if not isinstance(entry, dict):
            raise BadInputError(f"{where}: job {n}: must be a table")
        name = str(entry.get("name", f"job{n}"))
        at = f"{where}: job {n}" + (f" ({entry['name']})" if "name" in entry else "")
        bad = set(entry) - JOB_KEYS - ENTRY_KEYS
        if bad:
            raise BadInputError(f"{at}: unknown key {sorted(bad)[0]!r}")
        spec = {**defaults, **{k: v for k, v in entry.items() if k in JOB_KEYS}}
        for job in _expand_one(entry, spec, base, at, name):
            for out in job.outputs():
                key = os.path.realpath(out)
                if key in seen:
                    raise BadInputError(f"{at}: {job.label} writes {out}, as does {seen[key]}")
                if key == os.path.realpath(job.stage):
                    raise BadInputError(f"{at}: {job.label}: output {out} is the input stage")
                seen[key] = f"{job.entry.split(': ', 1)[-1]} {job.label}"
            jobs.append(job)
    return jobs


def _typed(spec, key, kind, at, default=None):
    value = spec.get(key, default)
    if value is None:
        return None
    if kind is bool and not isinstance(value, bool):
        raise BadInputError(f"{at}: {key} must be true or false, got {value!r}")
    if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise BadInputError(f"{at}: {key} must be an integer, got {value!r}")
    if kind is str and not isinstance(value, str):
        raise BadInputError(f"{at}: {key} must be a string, got {value!r}")
    return value


def _expand_one(entry, spec, base: Path, at: str, name: str) -> list[Job]:
    from .methods import DEFAULT_METHOD, METHODS
    from .usd.stage import parse_frames

    stage = _typed(entry, "stage", str, at)
    if not stage:
        raise BadInputError(f"{at}: no stage")
    if "target" in entry and "targets" in entry:
        raise BadInputError(f"{at}: give target or targets, not both")
    targets = entry.get("targets", [entry["target"]] if "target" in entry else None)
    if isinstance(targets, str):
        targets = [targets]
    if not targets or not isinstance(targets, list) or not all(isinstance(t, str) and t.startswith("/")
                                                                for t in targets):
        raise BadInputError(f"{at}: target(s) must be absolute prim paths such as \"/World/Char\"")
    if len(set(targets)) != len(targets):
        raise BadInputError(f"{at}: a target is listed twice")
    method = _typed(spec, "method", str, at, DEFAULT_METHOD)
    if method not in METHODS:
        raise BadInputError(f"{at}: unknown method {method!r}; choose one of {', '.join(sorted(METHODS))}")
    frames = _typed(spec, "frames", str, at)
    if frames is not None:
        try:
            parse_frames(frames)
        except BadInputError as exc:
            raise BadInputError(f"{at}: {exc}") from None
    options = {}
    weights = _typed(spec, "weights", str, at)
    if weights is not None:
        if method != "hmc":
            raise BadInputError(f"{at}: weights is for method hmc, not {method}")
        wpath = _resolve(weights, base)
        if not Path(wpath).is_file():
            raise BadInputError(f"{at}: {weights}: no such checkpoint file")
        options["checkpoint"] = wpath
    detail = _typed(spec, "detail", bool, at)
    if detail is not None:
        if method != "hmc":
            raise BadInputError(f"{at}: detail is for method hmc, not {method}")
        options["detail"] = detail
    top_k = _typed(spec, "top_k", int, at, 8)
    if not 1 <= top_k <= 16:
        raise BadInputError(f"{at}: top_k must be 1..16, got {top_k}")
    rig = bool(_typed(spec, "rig", bool, at, False))
    source = _typed(spec, "source", str, at)
    out_t = _typed(spec, "output", str, at, DEFAULT_OUTPUT)
    shot_t = _typed(spec, "shot", str, at)
    for key, tmpl in (("output", out_t), ("shot", shot_t)):
        if tmpl is not None and Path(tmpl).suffix.lower() not in (".usdc", ".usda", ".usd"):
            raise BadInputError(f"{at}: {key} {tmpl!r} must end in .usdc, .usda or .usd")

    pattern = _resolve(stage, base)
    # a file named with glob characters (shot[1].usda) is that file; otherwise a pattern is a glob,
    # which never picks up hmc-usd's own output layers (a second run's --resume must find the same jobs)
    magic = glob.has_magic(pattern) and not Path(pattern).is_file()
    stages = sorted(glob.glob(pattern, recursive=True)) if magic else [pattern]
    stages = [s for s in stages if Path(s).is_file()]
    if magic:
        stages = [s for s in stages if not is_hmc_output(s)]
    if not stages:
        raise BadInputError(f"{at}: stage {stage!r} matches no file (hmc-usd's own output layers are never jobs)"
                            if magic else f"{at}: stage {stage!r} not found")
    labels = target_labels(targets)
    jobs = []
    for s in stages:
        sp = Path(s)
        for target, label in zip(targets, labels):
            fill = {"stem": sp.stem, "target": label, "dir": str(sp.parent), "name": name}
            try:
                out = _resolve(out_t.format(**fill), base)
                shot = _resolve(shot_t.format(**fill), base) if shot_t else None
            except (KeyError, IndexError, ValueError) as exc:
                raise BadInputError(f"{at}: bad output/shot template ({type(exc).__name__}: {exc}); "
                                    "use {stem}, {target}, {dir}, {name}") from None
            jobs.append(Job(stage=str(sp.resolve()), target=target, output=out, source=source, frames=frames,
                            method=method, options=tuple(sorted(options.items())), rig=rig, shot=shot,
                            top_k=top_k, entry=at))
    return jobs


def _resolve(p: str, base: Path) -> str:
    p = Path(os.path.expanduser(p))
    return str(p if p.is_absolute() else (base / p).resolve())


def is_hmc_output(path) -> bool:
    """Whether ``path`` is a layer hmc-usd wrote: a result or rig layer (``customLayerData["hmcUsd"]``)
    or a shot layer (its first sublayer is one).  Reads layer metadata only."""
    from pxr import Sdf, Tf

    from .usd.layer_meta import PROVENANCE_KEY

    def meta(p):
        try:
            return Sdf.Layer.OpenAsAnonymous(str(p), metadataOnly=True)
        except Tf.ErrorException:
            return None

    with _quiet_usd():
        layer = meta(path)
        if layer is None:
            return False
        if PROVENANCE_KEY in dict(layer.customLayerData):
            return True
        subs = list(layer.subLayerPaths)
        if not subs or "://" in subs[0]:
            return False
        first = Path(subs[0]) if Path(subs[0]).is_absolute() else Path(path).parent / subs[0]
        sub = meta(first) if first.is_file() else None
        return sub is not None and PROVENANCE_KEY in dict(sub.customLayerData)


class _quiet_usd:
    """USD's diagnostics while the plan reads layers (a broken stage fails as its job, not here)."""

    def __enter__(self):
        from pxr import Tf

        self._ctx = Tf.DiagnosticTrap()
        self._trap = self._ctx.__enter__()
        return self

    def __exit__(self, *exc):
        self._trap.Clear()
        self._ctx.__exit__(None, None, None)
        return False


# --------------------------------------------------------------------------- the plan check

#: What the plan does with each job (:func:`plan`).
RUN, REPLACE, SKIP, REDO, REFUSE = "run", "replace", "skip (current)", "redo (stale)", "refuse (exists)"


def composed_files(stage: str) -> set:
    """Real paths of every file the stage composes: itself, sublayers, references, payloads, assets
    (``UsdUtils.ComputeAllDependencies``); just the stage when it cannot be read (its job will say why)."""
    from pxr import Tf, UsdUtils

    out = {os.path.realpath(stage)}
    with _quiet_usd():
        try:
            layers, assets, _ = UsdUtils.ComputeAllDependencies(stage)
        except Tf.ErrorException:
            return out
    out |= {os.path.realpath(layer.realPath) for layer in layers if layer.realPath}
    out |= {os.path.realpath(a) for a in assets if a and "://" not in a}
    return out


def _name_max(path: Path) -> int:
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    try:
        return os.pathconf(parent, "PC_NAME_MAX")
    except (OSError, ValueError, AttributeError):
        return 255


def plan(jobs, *, overwrite: bool = False, resume: bool = False):
    """The batch plan check, run before any job: what each job will do, or one line saying why not.

    Raises :class:`~hmc_usd.errors.BadInputError` (one line naming the file) when two jobs write one
    file, an output is any job's stage or a file a job's stage composes (sublayers, references,
    payloads, assets: :func:`composed_files`) or its weights, or an output's name is longer than
    the file system allows.  Returns ``(actions, refusal)``: one of :data:`RUN` (a new file),
    :data:`REPLACE` (``overwrite``), :data:`SKIP` / :data:`REDO` (``resume``: current / stale) or
    :data:`REFUSE` per job, and the line that refuses the run (an existing output without
    ``overwrite`` or ``resume``), or None.
    """
    jobs = list(jobs)
    seen = {}
    for job in jobs:
        for out in job.outputs():
            key = os.path.realpath(out)
            if key in seen:
                raise BadInputError(f"{out}: written by two jobs ({seen[key]} and {job.entry}: {job.label})")
            seen[key] = f"{job.entry}: {job.label}"
            p = Path(out)
            limit = _name_max(p)
            if len(os.fsencode(p.name)) > limit:
                raise BadInputError(f"{out}: output file name is {len(os.fsencode(p.name))} bytes, over the "
                                    f"file system's {limit} ({job.entry}: {job.label}); shorten the output template")
            if p.is_dir():
                raise BadInputError(f"{out}: output is a directory ({job.entry}: {job.label})")
    inputs = {}
    for job in jobs:
        if job.stage not in inputs:
            for f in composed_files(job.stage):
                inputs.setdefault(f, f"{job.entry}: {job.label}")
        ckpt = job.method_options.get("checkpoint")
        if ckpt:
            inputs.setdefault(os.path.realpath(ckpt), f"{job.entry}: {job.label} (its weights)")
    for key, writer in seen.items():
        if key in inputs:
            raise BadInputError(f"{key}: an output ({writer}) is an input of {inputs[key]}; "
                                "outputs never replace what a job reads")
    actions, refusal = [], None
    for job in jobs:
        there = [p for p in job.outputs() if os.path.lexists(p)]
        if not there:
            actions.append(RUN)
        elif resume:
            actions.append(SKIP if is_current(job) else REDO)
        elif overwrite:
            actions.append(REPLACE)
        else:
            actions.append(REFUSE)
            refusal = refusal or (f"{there[0]}: output exists ({job.entry}: {job.label}); "
                                  "pass --overwrite to replace it or --resume to keep current outputs")
    return actions, refusal


# --------------------------------------------------------------------------- resume


def expected_checksums(job: Job) -> dict:
    """The weights' and heads' checksums a job's result records (:func:`hmc_usd.methods.hmc.recorded_checksums`;
    none for methods without weights); no torch."""
    if job.method != "hmc":
        return {}
    from .methods.hmc import recorded_checksums

    return recorded_checksums(job.method_options)


def is_current(job: Job) -> bool:
    """Whether every output of ``job`` exists and its result layer records this job's inputs.

    Compares ``customLayerData["hmcUsd"]["inputs"]`` (stage files' content hash,
    method, weights checksum, source, frames, options, target) and ``topK`` with
    what the job would record now; any difference (or an unreadable layer) is stale.
    """
    from pxr import Sdf

    from .api import recorded_inputs
    from .usd.stage import open_stage
    from .usd.write import PROVENANCE_KEY

    if not all(Path(p).is_file() for p in job.outputs()):
        return False
    try:
        layer = Sdf.Layer.OpenAsAnonymous(job.output)
        rec = dict(layer.customLayerData.get(PROVENANCE_KEY, {})) if layer else {}
    except Exception:  # an unreadable or truncated file is stale
        return False
    got = rec.get("inputs")
    if not got:
        return False
    got = {str(k): (str(v) if not isinstance(v, str) else v) for k, v in dict(got).items()}

    class _M:  # what recorded_inputs reads of a method, without building it
        name = job.method

        @staticmethod
        def describe():
            return expected_checksums(job)

    try:
        stage = open_stage(job.stage)
        want = recorded_inputs(stage, job.stage, _M, job.method_options, source=job.source, frames=job.frames)
    except HmcError:
        return False
    want = {k: str(v) for k, v in dict(want, target=job.target).items()}
    return got == want and int(rec.get("topK", -1)) == min(job.top_k, int(rec.get("parts", job.top_k)))


# --------------------------------------------------------------------------- on a worker

#: (method, options) → built method, per process: a worker builds each once.
_METHODS: dict = {}


def _method(job: Job):
    from .methods import get_method

    key = (job.method, json.dumps(job.method_options, sort_keys=True, default=str))
    if key not in _METHODS:
        _METHODS[key] = get_method(job.method, **job.method_options)
    return _METHODS[key]


def _one_thread() -> None:
    """Torch on one thread: a Dask worker's parallelism is its own (one job per thread)."""
    import torch

    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def _first_line(exc) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    if isinstance(exc, HmcError):
        return text or type(exc).__name__
    if isinstance(exc, OSError) and exc.strerror:  # the environment: name too long, disk full, permissions
        return f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    return f"internal error: {type(exc).__name__}: {text}"


def _ours(path, receipts) -> bool:
    """Whether ``path`` is the file this run wrote (an attempt whose worker was lost afterwards):
    the same inode as its receipt (a commit links or renames the temporary, keeping its inode)."""
    got = (receipts or {}).get(str(path))
    if not got:
        return False
    try:
        st = os.stat(path)
    except OSError:
        return False
    return [st.st_dev, st.st_ino] == list(got)


def _precheck(job: Job, overwrite: bool, receipts) -> JobResult | None:
    """Before a job runs: done already (this run wrote every output before its worker was lost),
    failed (an output another run created meanwhile, a bad output path), or None: run it."""
    from .usd.paths import check_output_path

    outs = job.outputs()
    if receipts and all(_ours(p, receipts) for p in outs):
        return JobResult(job, "done", written=outs, worker=_worker_address())
    try:
        for p in outs:
            if not overwrite and os.path.lexists(p) and not _ours(p, receipts):
                raise BadInputError(f"{p}: output exists (written by another run meanwhile); "
                                    "pass --overwrite to replace it")
            Path(p).parent.mkdir(parents=True, exist_ok=True)
            check_output_path(p, True, "output")
    except Exception as exc:
        return JobResult(job, "failed", error=_first_line(exc), worker=_worker_address())
    return None


def _write(job: Job, result, overwrite: bool, token) -> list:
    """Write one job's layers (created exclusively unless ``overwrite``) and record a receipt of each."""
    written = result.write(job.output, rig=job.rig, top_k=job.top_k, shot_path=job.shot, overwrite=overwrite)
    files = [str(written[k]) for k in ("result", "rig", "shot", "shot_rig") if written.get(k)]
    if token:
        _record_receipts(token, files)
    return files


def _record_receipts(token: str, files) -> None:
    """Tell the scheduler which files (device, inode) this run wrote, so that a retry of a task whose
    worker was lost after writing them knows them as its own (and not another run's)."""
    try:
        from distributed import get_worker
        from distributed.utils import sync

        worker = get_worker()
    except (ImportError, ValueError):
        return
    for f in files:
        st = os.stat(f)
        sync(worker.loop, worker.scheduler.set_metadata, keys=[f"hmc-usd-batch-{token}", str(f)],
             value=[st.st_dev, st.st_ino], callback_timeout=30)


def run_job(job: Job, overwrite: bool = True, token: str | None = None, receipts=None) -> JobResult:
    """Run one job in this process: retarget and write its layers (atomically).

    ``overwrite=False`` creates each output exclusively: of two runs writing one new file, one
    writes it and the other's job fails with "output exists (written by another run meanwhile)".
    ``token`` / ``receipts``: the batch run's id and the files it already wrote (:func:`run_jobs`).
    Never raises for a job's failure: the result carries its one-line error
    (``file:prim: problem`` as ``hmc-usd retarget`` prints it).  The method and
    its per-character setups stay cached in the process for the next job.
    """
    from .api import retarget

    t0 = time.perf_counter()
    worker = _worker_address()
    early = _precheck(job, overwrite, receipts)
    if early is not None:
        return early
    try:
        _one_thread()
        result = retarget(job.stage, target=job.target, source=job.source, frames=job.frames,
                          method=_method(job), method_options=job.method_options or None, rig=job.rig)
        files = _write(job, result, overwrite, token)
        return JobResult(job, "done", written=files, seconds=time.perf_counter() - t0, worker=worker)
    except Exception as exc:  # HmcError: the job's one line; anything else a bug of ours, the batch goes on
        return JobResult(job, "failed", error=_first_line(exc), seconds=time.perf_counter() - t0, worker=worker)


def run_task(jobs, overwrite=True, token: str | None = None, receipts=None) -> list[JobResult]:
    """Run jobs of one stage and source (:func:`tasks`) in this process: one ``retarget_many``.

    ``overwrite``: one flag, or one per job (see :func:`run_job`).  Each job writes the layers it
    would write alone (byte for byte).  When the shared read or retarget fails, each job is run
    alone (:func:`run_job`), so every failure is reported against its own job and the others
    still complete.
    """
    from .api import retarget_many

    jobs = list(jobs)
    flags = list(overwrite) if isinstance(overwrite, (list, tuple)) else [bool(overwrite)] * len(jobs)
    out: list = [_precheck(job, flag, receipts) for job, flag in zip(jobs, flags)]
    todo = [k for k, r in enumerate(out) if r is None]
    if len(todo) == 1:
        k = todo[0]
        out[k] = run_job(jobs[k], flags[k], token, receipts)
    elif todo:
        t0 = time.perf_counter()
        worker = _worker_address()
        first = jobs[todo[0]]
        try:
            _one_thread()
            results = retarget_many(first.stage, [jobs[k].target for k in todo], source=first.source,
                                    frames=first.frames, method=_method(first),
                                    method_options=first.method_options or None, rig=first.rig)
        except Exception:
            results = None
        if results is None:
            for k in todo:
                out[k] = run_job(jobs[k], flags[k], token, receipts)
        else:
            shared = (time.perf_counter() - t0) / len(todo)
            for k, result in zip(todo, results):
                t1 = time.perf_counter()
                try:
                    files = _write(jobs[k], result, flags[k], token)
                    out[k] = JobResult(jobs[k], "done", written=files, seconds=shared + time.perf_counter() - t1,
                                       worker=worker)
                except Exception as exc:
                    out[k] = JobResult(jobs[k], "failed", error=_first_line(exc),
                                       seconds=shared + time.perf_counter() - t1, worker=worker)
    return out


def _worker_address():
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return None


# --------------------------------------------------------------------------- on the client


def tasks(jobs, max_targets: int = 8) -> list[list[int]]:
    """Jobs grouped into tasks: indices of jobs that share one stage read and one source's work.

    Jobs with the same stage, source, frames, method, options and ``rig`` run as one
    :func:`run_task` (``retarget_many``: the source is read, encoded and its pose codes
    computed once for all their targets), at most ``max_targets`` to a task.
    """
    by_key: dict = {}
    for i, job in enumerate(jobs):
        by_key.setdefault((job.stage, job.source, job.frames, job.method, job.options, job.rig), []).append(i)
    out = []
    for members in by_key.values():
        out += [members[k:k + max_targets] for k in range(0, len(members), max(1, max_targets))]
    return sorted(out, key=lambda m: m[0])


def placement(jobs, groups, workers) -> list:
    """A preferred worker per task: tasks onto the same targets (and method) share a worker.

    Tasks with the same (method, options, targets) go, largest first, to the worker
    with the fewest jobs so far, so each worker builds few target setups (they stay
    cached there) while the load stays even: a run of such tasks larger than a
    worker's fair share (⌈jobs / workers⌉) is split into pieces of that size first.
    Returns one address per task (None without workers).
    """
    import math

    workers = list(workers)
    if not workers:
        return [None] * len(groups)
    share = max(1, math.ceil(len(jobs) / len(workers)))
    by_key: dict = {}
    for g, members in enumerate(groups):
        first = jobs[members[0]]
        key = (first.method, first.options, tuple(sorted(jobs[i].target for i in members)))
        by_key.setdefault(key, []).append(g)
    pieces = []
    for gs in by_key.values():
        piece, size = [], 0
        for g in gs:
            if piece and size + len(groups[g]) > share:
                pieces.append(piece)
                piece, size = [], 0
            piece.append(g)
            size += len(groups[g])
        pieces.append(piece)
    load = {w: 0 for w in workers}
    where = [None] * len(groups)
    for piece in sorted(pieces, key=lambda p: (-sum(len(groups[g]) for g in p), p[0])):
        w = min(workers, key=lambda a: (load[a], workers.index(a)))
        for g in piece:
            where[g] = w
        load[w] += sum(len(groups[g]) for g in piece)
    return where


def default_workers() -> int:
    """Worker processes of the default LocalCluster: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


#: Every wait is bounded (seconds; the CLI's --connect-timeout, --worker-timeout, --job-timeout).
CONNECT_TIMEOUT = 30.0  # the scheduler answers a connection / a request
WORKER_TIMEOUT = 60.0  # a live worker exists (at the start, and whenever every worker is gone)
JOB_TIMEOUT = 3600.0  # one job runs (a task of k targets gets k times this)


def scheduler_address(text) -> str:
    """A Dask scheduler address checked before any connection: ``tcp://HOST:PORT`` (or ``tls://``, …;
    a bare ``HOST:PORT`` is tcp), else one :class:`~hmc_usd.errors.BadInputError` line."""
    if not isinstance(text, str) or not text.strip():
        raise BadInputError(f"--scheduler {text!r}: not a Dask scheduler address (expected tcp://HOST:PORT)")
    text = text.strip()
    try:
        from distributed.comm.addressing import parse_address, parse_host_port
        from distributed.comm.registry import backends
    except ImportError:
        raise HmcError(INSTALL_HINT) from None
    if any(c.isspace() for c in text):
        raise BadInputError(f"--scheduler {text!r}: not a Dask scheduler address (expected tcp://HOST:PORT)")
    scheme = text.split("://", 1)[0] if "://" in text else "tcp"
    if scheme not in backends or scheme == "inproc":
        raise BadInputError(f"--scheduler {text!r}: {scheme}:// is not a Dask protocol "
                            f"(use one of {', '.join(sorted(k + '://' for k in backends if k != 'inproc'))})")
    try:
        _, loc = parse_address(text if "://" in text else f"tcp://{text}")
        if scheme in ("tcp", "tls"):
            host, port = parse_host_port(loc)
            if not host or not 0 < int(port) < 65536:
                raise ValueError(loc)
    except (ValueError, TypeError):
        raise BadInputError(f"--scheduler {text!r}: not a Dask scheduler address (expected tcp://HOST:PORT)") from None
    return text if "://" in text else f"tcp://{text}"


def connect(address: str, timeout: float = CONNECT_TIMEOUT):
    """A ``distributed.Client`` of the scheduler at ``address``, or one HmcError line after ``timeout`` s.

    The connection runs in a thread that is given up after ``timeout``: a listener that accepts and
    never answers leaves ``Client(…, timeout=)`` waiting forever."""
    import threading

    address = scheduler_address(address)
    try:
        from distributed import Client
    except ImportError:
        raise HmcError(INSTALL_HINT) from None
    box: dict = {}

    def go():
        try:
            box["client"] = Client(address, timeout=timeout)
        except BaseException as exc:  # noqa: BLE001 - reported below
            box["error"] = exc

    thread = threading.Thread(target=go, name="hmc-usd-connect", daemon=True)
    thread.start()
    thread.join(timeout + 1.0)
    if "client" in box:
        return box["client"]
    why = f" ({_one(box['error'])})" if "error" in box else ""
    raise HmcError(f"--scheduler {address}: the Dask scheduler did not answer within {timeout:g} s{why} "
                   "(--connect-timeout)")


def _one(exc) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def local_cluster(workers: int | None = None):
    """A ``LocalCluster`` of ``workers`` processes, one thread each (torch is set to one thread per job).

    No dashboard, and the scheduler's HTTP server on a free loopback port: the default :8787 warns
    "Port 8787 is already in use" whenever another cluster runs on the machine."""
    try:
        from distributed import LocalCluster
    except ImportError:
        raise HmcError(INSTALL_HINT) from None
    env = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    import logging

    return LocalCluster(n_workers=int(workers or default_workers()), threads_per_worker=1, processes=True,
                        host="127.0.0.1", dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                        env=env, silence_logs=logging.ERROR)


def _check_options(client, max_targets, workers, retries, timeouts) -> None:
    if client is not None and isinstance(client, (str, bytes, os.PathLike)):
        raise BadInputError(f"client {client!r}: expected a distributed.Client; for a scheduler's address "
                            "pass scheduler=\"tcp://HOST:PORT\"")
    if client is not None and not hasattr(client, "submit"):
        raise BadInputError(f"client: expected a distributed.Client, got {type(client).__name__}")
    for name, value, low in (("max_targets", max_targets, 1), ("workers", workers, 1), ("retries", retries, 0)):
        if value is None and name == "workers":
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise BadInputError(f"{name} must be an integer >= {low}, got {value!r}")
    for name, value in timeouts.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise BadInputError(f"{name} must be a number of seconds > 0, got {value!r}")


def run_jobs(jobs, client=None, *, scheduler: str | None = None, workers: int | None = None, retries: int = 2,
             resume: bool = False, overwrite: bool = False, progress=None, max_targets: int = 8,
             connect_timeout: float = CONNECT_TIMEOUT, worker_timeout: float = WORKER_TIMEOUT,
             job_timeout: float = JOB_TIMEOUT) -> list[JobResult]:
    """Run ``jobs`` on a Dask cluster; one :class:`JobResult` per job, in the jobs' order.

    The plan check (:func:`plan`) runs first: an output that another job writes, that is an
    input of any job or that exists without ``overwrite`` / ``resume`` refuses the whole run
    (:class:`~hmc_usd.errors.BadInputError`) before anything runs.

    Parameters
    ----------
    jobs : list[Job]
    client : distributed.Client, optional
        An existing cluster's client (kept open).
    scheduler : str, optional
        Or a scheduler's address (``tcp://HOST:PORT``), connected within ``connect_timeout``;
        default: a :func:`local_cluster` of ``workers``; both closed at the end.
    retries : int
        Times a task is rerun after its worker was lost (killed, gone); then its jobs fail.
    resume : bool
        Skip jobs whose outputs are current (:func:`is_current`); redo stale ones.
    overwrite : bool
        Replace existing outputs (implied for the stale outputs of ``resume``).  Without it every
        new output is created exclusively: of two runs writing one file, one writes it and the
        other's job fails ("written by another run meanwhile").
    progress : callable(JobResult), optional
        Called as each job finishes (or is skipped).
    max_targets : int
        Targets of one stage run together in one task (:func:`tasks`).
    connect_timeout, worker_timeout, job_timeout : float
        Seconds: for the scheduler to answer; for a live worker (at the start, or once every
        worker is gone); for one job (a task of k targets gets k times this; its worker is then
        no longer given work).  What did not answer in time is named in one line.
    """
    _check_options(client, max_targets, workers, retries,
                   {"connect_timeout": connect_timeout, "worker_timeout": worker_timeout, "job_timeout": job_timeout})
    jobs = list(jobs)
    actions, refusal = plan(jobs, overwrite=overwrite, resume=resume)
    if refusal:
        raise BadInputError(refusal)
    if scheduler is not None:
        scheduler = scheduler_address(scheduler)
    results: list = [None] * len(jobs)
    todo = []
    for i, (job, action) in enumerate(zip(jobs, actions)):
        if action == SKIP:
            results[i] = JobResult(job, "skipped", written=job.outputs())
            if progress:
                progress(results[i])
        else:
            todo.append(i)
    if not todo:
        return results
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise HmcError(INSTALL_HINT) from None

    own = None
    where = scheduler or "the local cluster"
    if client is None and scheduler is not None:
        client = connect(scheduler, connect_timeout)
        own = "client"
    elif client is None:
        cluster = local_cluster(workers)
        from distributed import Client

        client = Client(cluster)
        own = cluster
    else:
        where = str(getattr(getattr(client, "scheduler", None), "address", None) or "the scheduler")
    flags = [overwrite or action in (REPLACE, REDO) for action in actions]
    try:
        farm = _Farm(client, jobs, flags, where=where, retries=retries, connect_timeout=connect_timeout,
                     worker_timeout=worker_timeout, job_timeout=job_timeout, progress=progress)
        farm.run(todo, max_targets, results)
    finally:
        if own is not None:
            try:
                client.close(timeout=10)
            except Exception:  # noqa: BLE001 - closing a client whose scheduler is gone
                pass
            if own != "client":
                try:
                    own.close(timeout=30)
                except Exception:  # noqa: BLE001
                    pass
    return results


class _Farm:
    """The client's side of a run: tasks given to live workers, each restricted to its worker.

    Dask alone leaves a task whose only worker died pinned to that worker's address (state
    "no-worker" forever, also once a restarted worker joins), so the client places every task itself:
    it polls the scheduler's worker list (bounded requests), reruns a task whose worker is gone on
    a live one (``retries`` times, then its jobs fail), gives up a task over its time limit, and
    fails what is left when no worker has been alive for ``worker_timeout`` seconds.  A retried task
    gets the receipts of the files this run already wrote (scheduler metadata), so it neither redoes
    them nor mistakes them for another run's.
    """

    POLL = 1.0  # seconds between looks at the scheduler's worker list

    def __init__(self, client, jobs, flags, *, where, retries, connect_timeout, worker_timeout, job_timeout,
                 progress):
        import uuid

        self.client, self.jobs, self.flags, self.where = client, jobs, flags, where
        self.retries, self.connect_timeout = retries, connect_timeout
        self.worker_timeout, self.job_timeout = worker_timeout, job_timeout
        self.progress = progress
        self.token = uuid.uuid4().hex[:16]

    def _rpc(self, func, **kwargs):
        return self.client.sync(func, callback_timeout=self.connect_timeout, **kwargs)

    def _live(self):
        """{address: threads} of the scheduler's running workers, or None when it does not answer."""
        try:
            info = self._rpc(self.client.scheduler.identity)
        except Exception:  # noqa: BLE001 - unreachable, closed, timed out: the caller bounds how long
            return None
        out = {}
        for addr, w in dict(info.get("workers", {})).items():
            if str(w.get("status", "running")) in ("running", "Status.running"):
                out[addr] = max(1, int(w.get("nthreads", 1) or 1))
        return out

    def _receipts(self):
        try:
            got = self._rpc(self.client.scheduler.get_metadata, keys=[f"hmc-usd-batch-{self.token}"], default=None)
        except Exception:  # noqa: BLE001
            return {}
        return dict(got or {})

    def run(self, todo, max_targets, results) -> None:
        from distributed import wait

        time_limit = self.job_timeout
        groups = [[todo[k] for k in g] for g in tasks([self.jobs[i] for i in todo], max_targets)]
        live = self._wait_for_workers()
        where = placement(self.jobs, groups, sorted(live))
        pref = dict(enumerate(where))
        pending = collections.deque(sorted(range(len(groups)), key=lambda g: groups[g][0]))
        inflight: dict = {}  # future -> (group, worker, started)
        attempts = collections.Counter()
        wedged: set = set()
        last_poll, unreachable_since, alone_since = time.monotonic(), None, None

        def finish(g, done):
            for i, res in zip(groups[g], done):
                results[i] = res
                if self.progress:
                    self.progress(res)

        def fail(g, error):
            finish(g, [JobResult(self.jobs[i], "failed", error=error) for i in groups[g]])

        def lost(g, addr):
            """Group ``g``'s worker ``addr`` died under it: run it again elsewhere, or fail past --retries."""
            attempts[g] += 1
            if attempts[g] > self.retries:
                fail(g, f"its worker {addr} was lost while running it, {attempts[g]} times "
                        f"(--retries {self.retries})")
            else:
                pref[g] = None
                pending.appendleft(g)

        while pending or inflight:
            now = time.monotonic()
            if now - last_poll >= self.POLL:
                last_poll = now
                got = self._live()
                if got is None:
                    unreachable_since = unreachable_since or now
                    if now - unreachable_since > self.connect_timeout:
                        error = (f"the Dask scheduler {self.where} stopped answering for "
                                 f"{self.connect_timeout:g} s (--connect-timeout)")
                        for fut, (g, _, _) in list(inflight.items()):
                            fail(g, error)
                        while pending:
                            fail(pending.popleft(), error)
                        return
                else:
                    unreachable_since, live = None, got
            # a task whose worker is gone: rerun elsewhere (Dask would keep it pinned to the dead address)
            for fut, (g, addr, _) in list(inflight.items()):
                if addr not in live:
                    del inflight[fut]
                    fut.release()
                    lost(g, addr)
            for fut, (g, addr, started) in list(inflight.items()):
                limit = time_limit * len(groups[g])
                if now - started > limit:
                    del inflight[fut]
                    fut.release()
                    wedged.add(addr)
                    fail(g, f"worker {addr} did not finish it within {limit:g} s "
                            f"(--job-timeout {time_limit:g} s a job); no more work goes to that worker")
            usable = {a: n for a, n in live.items() if a not in wedged}
            if not usable:
                alone_since = alone_since or now
                if now - alone_since > self.worker_timeout:
                    error = (f"no Dask worker alive at {self.where} for {self.worker_timeout:g} s "
                             "(--worker-timeout)")
                    for fut, (g, _, _) in list(inflight.items()):
                        fut.release()
                        fail(g, error)
                    while pending:
                        fail(pending.popleft(), error)
                    return
            else:
                alone_since = None
            busy = collections.Counter(a for _, a, _ in inflight.values())
            for addr in sorted(usable):
                while pending and busy[addr] < usable[addr]:
                    g = self._pick(addr, pending, pref, usable)
                    pending.remove(g)
                    pref[g] = addr
                    inflight[self._submit(groups[g], addr, attempts[g])] = (g, addr, time.monotonic())
                    busy[addr] += 1
            if not inflight:
                time.sleep(0.2)
                continue
            try:
                done, _ = wait(list(inflight), timeout=0.5, return_when="FIRST_COMPLETED")
            except TimeoutError:
                done = ()
            for fut in done:
                if fut not in inflight:
                    continue
                g, addr, _ = inflight.pop(fut)
                if fut.status == "finished":
                    try:
                        finish(g, fut.result(timeout=self.connect_timeout))
                        continue
                    except Exception:  # noqa: BLE001 - its result went with its worker: rerun
                        pass
                elif fut.status == "error":
                    try:
                        exc = fut.exception(timeout=self.connect_timeout)
                    except Exception as e:  # noqa: BLE001
                        exc = e
                    fail(g, f"internal error: the task failed on {addr}: {_one(exc)}")
                    continue
                fut.release()
                lost(g, addr)
        try:
            self._rpc(self.client.scheduler.set_metadata, keys=[f"hmc-usd-batch-{self.token}"], value=None)
        except Exception:  # noqa: BLE001 - only tidying
            pass

    def _wait_for_workers(self) -> dict:
        deadline = time.monotonic() + self.worker_timeout
        unanswered = time.monotonic()
        while True:
            live = self._live()
            now = time.monotonic()
            if live:
                return live
            if live is None and now - unanswered > self.connect_timeout:
                raise HmcError(f"the Dask scheduler {self.where} did not answer within {self.connect_timeout:g} s "
                               "(--connect-timeout)")
            if live is not None:
                unanswered = now
            if now > deadline:
                raise HmcError(f"the Dask scheduler {self.where} has no workers (none joined within "
                               f"{self.worker_timeout:g} s, --worker-timeout); start some: "
                               f"dask worker {self.where} --nthreads 1")
            time.sleep(0.5)

    @staticmethod
    def _pick(addr, pending, pref, usable):
        """The next task for ``addr``: its own, then one whose worker is gone, then the last one queued
        for the busiest other worker (its targets' setups are then built twice, once on each)."""
        for g in pending:
            if pref[g] == addr:
                return g
        for g in pending:
            if pref[g] not in usable:
                return g
        counts = collections.Counter(pref[g] for g in pending)
        victim = max(sorted(counts), key=lambda a: counts[a])
        for g in reversed(pending):
            if pref[g] == victim:
                return g
        return pending[0]

    def _submit(self, members, addr, attempt):
        receipts = None
        if attempt:
            outs = {p for i in members for p in self.jobs[i].outputs()}
            receipts = {p: v for p, v in self._receipts().items() if p in outs}
        key = f"hmc-usd-jobs-{'-'.join(map(str, members))}-{os.getpid()}-{time.time_ns()}"
        return self.client.submit(run_task, [self.jobs[i] for i in members], [self.flags[i] for i in members],
                                  self.token, receipts, key=key, workers=[addr], allow_other_workers=False,
                                  pure=False)


def batch(jobs, client=None, **kwargs) -> list[JobResult]:
    """Run a batch: ``jobs`` is a jobs file's path, or a list of :class:`Job` or ``[[job]]``-style dicts.

    Dicts take the jobs file's keys (paths relative to the current folder).
    Keyword arguments as :func:`run_jobs` (``scheduler="tcp://HOST:PORT"`` for a scheduler's
    address; ``client`` is a ``distributed.Client``).  Bad arguments raise
    :class:`~hmc_usd.errors.BadInputError`.  See :func:`hmc_usd.batch`.
    """
    if isinstance(jobs, (str, os.PathLike)):
        jobs = load_jobs(jobs)
    elif isinstance(jobs, (list, tuple)):
        jobs = list(jobs)
        if not jobs:
            raise BadInputError("jobs: an empty list (give a jobs file, Job objects or [[job]]-style dicts)")
        if all(isinstance(j, dict) for j in jobs):
            jobs = expand_entries(jobs, base=Path.cwd(), where="jobs")
        elif not all(isinstance(j, Job) for j in jobs):
            raise BadInputError("jobs must be all Job objects or all [[job]]-style dicts")
    else:
        raise BadInputError(f"jobs must be a jobs file's path, Job objects or [[job]]-style dicts, "
                            f"got {type(jobs).__name__}")
    return run_jobs(jobs, client, **kwargs)
