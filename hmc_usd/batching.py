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

Running: :func:`run_jobs` submits Dask tasks to a ``distributed`` client (a
``LocalCluster`` by default).  A task is the jobs of one stage and source
(:func:`tasks`): one ``retarget_many``, so the stage is read and the source
encoded and posed once for all its targets, as ``hmc-usd retarget`` does with
several ``--target``.  Workers keep state between tasks: the method (torch, the
weights) is built once per worker process and
:class:`~hmc_usd.methods.hmc.HMCMethod` caches each character's setup
(working mesh, hierarchy, skinning, encoding) by its rest mesh, so tasks onto
the same targets are placed on the same worker (:func:`placement`).  A job that
fails is reported with its one-line error and the others go on; a task whose
worker dies is rescheduled by Dask.  Outputs are written atomically (the
writer's temporary-file-then-rename) and record what they were made from
(``customLayerData["hmcUsd"]["inputs"]``, :func:`hmc_usd.api.recorded_inputs`),
which ``resume`` compares to skip current outputs and redo stale ones.

A job run here writes exactly the layers of the matching ``hmc-usd retarget``
command (:meth:`Job.command`).  ``dask.distributed`` is imported only to run
jobs (the ``batch`` extra); planning and :func:`run_job` need only the core.
"""

from __future__ import annotations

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
    stages = sorted(glob.glob(pattern, recursive=True)) if glob.has_magic(pattern) else [pattern]
    stages = [s for s in stages if Path(s).is_file()]
    if not stages:
        raise BadInputError(f"{at}: stage {stage!r} matches no file" if glob.has_magic(pattern)
                            else f"{at}: stage {stage!r} not found")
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


def run_job(job: Job, overwrite: bool = True) -> JobResult:
    """Run one job in this process: retarget and write its layers (atomically).

    Never raises for a job's failure: the result carries its one-line error
    (``file:prim: problem`` as ``hmc-usd retarget`` prints it).  The method and
    its per-character setups stay cached in the process for the next job.
    """
    from .api import retarget
    from .usd.paths import check_output_path

    t0 = time.perf_counter()
    worker = _worker_address()
    try:
        _one_thread()
        for p in job.outputs():
            Path(p).parent.mkdir(parents=True, exist_ok=True)
            check_output_path(p, overwrite, "output")
        result = retarget(job.stage, target=job.target, source=job.source, frames=job.frames,
                          method=_method(job), method_options=job.method_options or None, rig=job.rig)
        written = result.write(job.output, rig=job.rig, top_k=job.top_k, shot_path=job.shot)
        files = [str(written[k]) for k in ("result", "rig", "shot", "shot_rig") if written.get(k)]
        return JobResult(job, "done", written=files, seconds=time.perf_counter() - t0, worker=worker)
    except HmcError as exc:
        return JobResult(job, "failed", error=str(exc).splitlines()[0] if str(exc) else type(exc).__name__,
                         seconds=time.perf_counter() - t0, worker=worker)
    except Exception as exc:  # a bug of ours: reported like the CLI's internal error, the batch goes on
        first = str(exc).splitlines()[0] if str(exc) else ""
        return JobResult(job, "failed", error=f"internal error: {type(exc).__name__}: {first}",
                         seconds=time.perf_counter() - t0, worker=worker)


def run_task(jobs, overwrite: bool = True) -> list[JobResult]:
    """Run jobs of one stage and source (:func:`tasks`) in this process: one ``retarget_many``.

    Each job writes the layers it would write alone (byte for byte).  When the shared
    read or retarget fails, each job is run alone (:func:`run_job`), so every failure
    is reported against its own job and the others still complete.
    """
    from .api import retarget_many
    from .usd.paths import check_output_path

    jobs = list(jobs)
    if len(jobs) == 1:
        return [run_job(jobs[0], overwrite)]
    t0 = time.perf_counter()
    worker = _worker_address()
    first = jobs[0]
    try:
        _one_thread()
        for job in jobs:
            for p in job.outputs():
                Path(p).parent.mkdir(parents=True, exist_ok=True)
                check_output_path(p, overwrite, "output")
        results = retarget_many(first.stage, [j.target for j in jobs], source=first.source, frames=first.frames,
                                method=_method(first), method_options=first.method_options or None, rig=first.rig)
    except Exception:
        return [run_job(job, overwrite) for job in jobs]
    shared = (time.perf_counter() - t0) / len(jobs)
    out = []
    for job, result in zip(jobs, results):
        t1 = time.perf_counter()
        try:
            written = result.write(job.output, rig=job.rig, top_k=job.top_k, shot_path=job.shot)
            files = [str(written[k]) for k in ("result", "rig", "shot", "shot_rig") if written.get(k)]
            out.append(JobResult(job, "done", written=files, seconds=shared + time.perf_counter() - t1,
                                 worker=worker))
        except Exception as exc:
            first_line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            error = first_line if isinstance(exc, HmcError) else f"internal error: {type(exc).__name__}: {first_line}"
            out.append(JobResult(job, "failed", error=error, seconds=shared + time.perf_counter() - t1,
                                 worker=worker))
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


def local_cluster(workers: int | None = None):
    """A ``LocalCluster`` of ``workers`` processes, one thread each (torch is set to one thread per job)."""
    try:
        from distributed import LocalCluster
    except ImportError:
        raise HmcError(INSTALL_HINT) from None
    env = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    import logging

    return LocalCluster(n_workers=int(workers or default_workers()), threads_per_worker=1, processes=True,
                        dashboard_address=None, env=env, silence_logs=logging.ERROR)


def run_jobs(jobs, client=None, *, workers: int | None = None, retries: int = 2, resume: bool = False,
             overwrite: bool = False, progress=None, max_targets: int = 8) -> list[JobResult]:
    """Run ``jobs`` on a Dask cluster; one :class:`JobResult` per job, in the jobs' order.

    Parameters
    ----------
    jobs : list[Job]
    client : distributed.Client, optional
        An existing cluster's client; default: a :func:`local_cluster` of ``workers``,
        closed at the end.
    retries : int
        Dask ``retries=`` of each task (a task whose worker is lost is rescheduled by the
        scheduler, up to ``distributed.scheduler.allowed-failures`` times).
    resume : bool
        Skip jobs whose outputs are current (:func:`is_current`); redo stale ones.
    overwrite : bool
        Replace existing outputs (implied for the stale outputs of ``resume``).
    progress : callable(JobResult), optional
        Called as each job finishes (or is skipped).
    max_targets : int
        Targets of one stage run together in one task (:func:`tasks`).
    """
    jobs = list(jobs)
    if not (overwrite or resume):
        for job in jobs:
            there = [p for p in job.outputs() if Path(p).exists()]
            if there:
                raise BadInputError(f"{job.entry}: {job.label}: {there[0]} exists; "
                                    "pass --overwrite to replace it or --resume to keep current outputs")
    results: list = [None] * len(jobs)
    todo = []
    for i, job in enumerate(jobs):
        if resume and is_current(job):
            results[i] = JobResult(job, "skipped", written=job.outputs())
            if progress:
                progress(results[i])
        else:
            todo.append(i)
    if not todo:
        return results
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise HmcError(INSTALL_HINT) from None

    own = None
    if client is None:
        own = local_cluster(workers)
        client = Client(own)
    try:
        addrs = sorted(client.scheduler_info(n_workers=-1)["workers"]) if _takes_n_workers(client) \
            else sorted(client.scheduler_info()["workers"])
        pending = [jobs[i] for i in todo]
        groups = [[todo[k] for k in g] for g in tasks(pending, max_targets)]
        where = placement(jobs, groups, addrs)
        futures = {}
        for members, w in zip(groups, where):
            key = f"hmc-usd-jobs-{'-'.join(map(str, members))}-{os.getpid()}-{time.time_ns()}"
            # overwrite=True: existing outputs were refused above unless overwrite / resume, so what a
            # task finds is its own earlier attempt's (a worker lost mid-task)
            fut = client.submit(run_task, [jobs[i] for i in members], True, key=key,
                                workers=[w] if w else None, allow_other_workers=True, retries=retries, pure=False)
            futures[fut] = members
        for fut in as_completed(futures):
            members = futures[fut]
            try:
                done = fut.result()
            except Exception as exc:  # the task itself was lost (e.g. its workers kept dying)
                first = str(exc).splitlines()[0] if str(exc) else ""
                done = [JobResult(jobs[i], "failed", error=f"{type(exc).__name__}: {first}") for i in members]
            for i, res in zip(members, done):
                results[i] = res
                if progress:
                    progress(res)
    finally:
        if own is not None:
            client.close()
            own.close()
    return results


def _takes_n_workers(client) -> bool:
    import inspect

    try:
        return "n_workers" in inspect.signature(client.scheduler_info).parameters
    except (TypeError, ValueError):
        return False


def batch(jobs, client=None, **kwargs) -> list[JobResult]:
    """Run a batch: ``jobs`` is a jobs file's path, or a list of :class:`Job` or ``[[job]]``-style dicts.

    Dicts take the jobs file's keys (paths relative to the current folder).
    Keyword arguments as :func:`run_jobs`.  See :func:`hmc_usd.batch`.
    """
    if isinstance(jobs, (str, os.PathLike)):
        jobs = load_jobs(jobs)
    else:
        jobs = list(jobs)
        if jobs and all(isinstance(j, dict) for j in jobs):
            jobs = expand_entries(jobs, base=Path.cwd(), where="jobs")
        elif not all(isinstance(j, Job) for j in jobs):
            raise BadInputError("jobs must be a jobs file, Job objects or job dicts")
    return run_jobs(jobs, client, **kwargs)
