"""``hmc-usd batch JOBS``: many (shot, target) retargets on a Dask cluster.

JOBS is a TOML jobs file (schema: :mod:`hmc_usd.batching`; sample:
``sample_stages/jobs.toml``).  Without ``--scheduler`` a ``LocalCluster`` of
``--workers`` processes (one thread each) runs on this machine.  Exit codes:
0 every job done (or current under ``--resume``), 1 some job failed (each
failure is printed as one line), 2 the JOBS file is bad (one line naming the
file and the entry).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from .options import emit, json_opt, overwrite_opt, quiet_opt


@click.command("batch")
@click.argument("jobs_path", metavar="JOBS", type=click.Path(path_type=Path, dir_okay=False))
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="An existing Dask scheduler (tcp://host:8786); default: a LocalCluster on this machine.")
@click.option("--workers", "-w", type=click.IntRange(1, None), default=None,
              help="LocalCluster worker processes (one thread each; default: this machine's CPUs).")
@click.option("--retries", type=click.IntRange(0, None), default=2, show_default=True,
              help="Dask retries of a job's task.")
@click.option("--resume", is_flag=True,
              help="Skip jobs whose outputs exist and record the same inputs (stage files' hash, method, "
                   "weights); redo stale ones.")
@click.option("--dry-run", is_flag=True, help="Print the plan (jobs, outputs, what --resume would skip); run nothing.")
@overwrite_opt
@quiet_opt
@json_opt
def batch_cmd(jobs_path, scheduler, workers, retries, resume, dry_run, overwrite, quiet, as_json):
    """Run every job of the JOBS file (TOML) on Dask; each job writes what `hmc-usd retarget` would.

    \b
    $ hmc-usd batch jobs.toml --workers 2
    $ hmc-usd batch jobs.toml --scheduler tcp://farm:8786 --resume --json
    """
    from ..batching import INSTALL_HINT, is_current, load_jobs, placement, run_jobs, tasks

    t_start = time.perf_counter()
    jobs = load_jobs(jobs_path)
    if scheduler and workers:
        from ..errors import BadInputError

        raise BadInputError("--workers sizes the local cluster; it cannot be used with --scheduler")
    if dry_run:
        groups = tasks(jobs)
        places = placement(jobs, groups, [f"worker {k}" for k in range(workers or _local_workers())]) \
            if not scheduler else [None] * len(groups)
        where, task_of = [None] * len(jobs), [0] * len(jobs)
        for t, (members, w) in enumerate(zip(groups, places)):
            for i in members:
                where[i], task_of[i] = w, t
        plan = []
        for job, w, t in zip(jobs, where, task_of):
            skip = resume and is_current(job)
            plan.append({"job": job.label, "entry": job.entry, "outputs": job.outputs(), "method": job.method,
                         "frames": job.frames, "worker": w, "task": t,
                         "action": "skip (current)" if skip else "run",
                         "command": job.command()})
        lines = [f"{len(jobs)} jobs from {jobs_path}" + (f" on {scheduler}" if scheduler else
                                                       f" on a local cluster of {workers or _local_workers()} workers")]
        lines += [f"  {p['action']:>15}  {p['job']} -> {p['outputs'][0]}  [task {p['task']}"
                  + (f", {p['worker']}]" if p["worker"] else "]") for p in plan]
        emit({"jobs": plan, "count": len(jobs)}, as_json, False, lines)
        return

    try:
        from distributed import Client
    except ImportError:
        from ..errors import HmcError

        raise HmcError(INSTALL_HINT) from None

    bar = None
    if not (quiet or as_json):
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="batch", unit="job", file=sys.stderr, dynamic_ncols=True)

    def progress(res):
        if bar is not None:
            if res.status == "failed":
                bar.write(f"failed: {res.job.label}: {res.error}", file=sys.stderr)
            bar.update(1)

    client = Client(scheduler) if scheduler else None
    try:
        results = run_jobs(jobs, client, workers=workers, retries=retries, resume=resume, overwrite=overwrite,
                           progress=progress)
    finally:
        if bar is not None:
            bar.close()
        if client is not None:
            client.close()
    total = time.perf_counter() - t_start
    counts = {s: sum(r.status == s for r in results) for s in ("done", "skipped", "failed")}
    summary = {"jobs": len(results), **counts, "seconds": round(total, 3),
               "results": [r.to_dict() for r in results]}
    lines = [f"failed: {r.job.label} ({r.job.entry}): {r.error}" for r in results if r.status == "failed"]
    lines.append(f"{len(results)} jobs: {counts['done']} done, {counts['skipped']} skipped (current), "
                 f"{counts['failed']} failed in {total:.1f} s")
    emit(summary, as_json, quiet, lines)
    if quiet and counts["failed"] and not as_json:
        for line in lines[:-1]:
            click.echo(line, err=True)
    if counts["failed"]:
        raise click.exceptions.Exit(1)


def _local_workers() -> int:
    from ..batching import default_workers

    return default_workers()
