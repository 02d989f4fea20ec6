"""``hmc-usd batch JOBS``: many (shot, target) retargets on a Dask cluster.

JOBS is a TOML jobs file (schema: :mod:`hmc_usd.batching`; sample:
``sample_stages/jobs.toml``).  Without ``--scheduler`` a ``LocalCluster`` of
``--workers`` processes (one thread each) runs on this machine.  Exit codes:
0 every job done (or current under ``--resume``), 1 some job failed (each
failure is printed as one line, then a last line counting them), 2 the JOBS
file or the plan is bad (one line naming the file: two jobs writing one file,
an output that is an input of a job, an existing output without
``--overwrite`` / ``--resume``, a bad ``--scheduler``).  Every wait is bounded
(``--connect-timeout``, ``--worker-timeout``, ``--job-timeout``).  The farm
operator's view is ``docs/farm.md``.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import click

from .options import emit, json_opt, overwrite_opt, quiet_opt
from ..batching import CONNECT_TIMEOUT, JOB_TIMEOUT, WORKER_TIMEOUT


def _seconds(ctx, param, value):
    if value is not None and not value > 0:
        raise click.BadParameter(f"must be > 0 seconds, got {value:g}")
    return value


@click.command("batch")
@click.argument("jobs_path", metavar="JOBS", type=click.Path(path_type=Path, dir_okay=False))
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="An existing Dask scheduler (tcp://host:8786); default: a LocalCluster on this machine.")
@click.option("--workers", "-w", type=click.IntRange(1, None), default=None,
              help="LocalCluster worker processes (one thread each; default: this machine's CPUs).")
@click.option("--retries", type=click.IntRange(0, None), default=2, show_default=True,
              help="Times a task is rerun on another worker after its worker was lost (killed, gone); "
                   "then its jobs fail.")
@click.option("--connect-timeout", type=float, default=CONNECT_TIMEOUT, show_default=True, metavar="SECONDS",
              callback=_seconds, help="Wait at most this long for the scheduler to answer (connecting, and any "
                                      "request during the run).")
@click.option("--worker-timeout", type=float, default=WORKER_TIMEOUT, show_default=True, metavar="SECONDS",
              callback=_seconds, help="Wait at most this long for a live worker, at the start and whenever every "
                                      "worker is gone; then the jobs left fail.")
@click.option("--job-timeout", type=float, default=JOB_TIMEOUT, show_default=True, metavar="SECONDS",
              callback=_seconds, help="A job running longer fails (a task of k targets gets k times this), and "
                                      "its worker gets no more work.")
@click.option("--resume", is_flag=True,
              help="Skip jobs whose outputs exist and record the same inputs (stage files' hash, method, "
                   "weights); redo stale ones.")
@click.option("--dry-run", is_flag=True,
              help="Check the plan and print what a run would do with each job (run, replace, skip, redo, "
                   "refuse); run nothing.")
@overwrite_opt
@quiet_opt
@json_opt
def batch_cmd(jobs_path, scheduler, workers, retries, connect_timeout, worker_timeout, job_timeout, resume, dry_run,
              overwrite, quiet, as_json):
    """Run every job of the JOBS file (TOML) on Dask; each job writes what `hmc-usd retarget` would.

    Before any job runs, the plan is checked: every output distinct, none an input of any job
    (its stage or a layer the stage composes), none existing without --overwrite or --resume.
    New outputs are created exclusively: of two runs writing one file, one writes it and the
    other's job fails. Exit codes: 0 all done, 1 some job failed, 2 bad JOBS file or plan.

    \b
    $ hmc-usd batch jobs.toml --workers 2
    $ hmc-usd batch jobs.toml --scheduler tcp://farm:8786 --resume --json
    """
    from ..batching import INSTALL_HINT, load_jobs, placement, plan, run_jobs, scheduler_address, tasks
    from ..errors import BadInputError, HmcError

    t_start = time.perf_counter()
    jobs = load_jobs(jobs_path)
    if scheduler and workers:
        raise BadInputError("--workers sizes the local cluster; it cannot be used with --scheduler")
    if scheduler is not None:
        scheduler = scheduler_address(scheduler)
    if dry_run:
        actions, refusal = plan(jobs, overwrite=overwrite, resume=resume)
        groups = tasks(jobs)
        places = placement(jobs, groups, [f"worker {k}" for k in range(workers or _local_workers())]) \
            if not scheduler else [None] * len(groups)
        where, task_of = [None] * len(jobs), [0] * len(jobs)
        for t, (members, w) in enumerate(zip(groups, places)):
            for i in members:
                where[i], task_of[i] = w, t
        rows = []
        for job, w, t, action in zip(jobs, where, task_of, actions):
            rows.append({"job": job.label, "entry": job.entry, "outputs": job.outputs(), "method": job.method,
                         "frames": job.frames, "worker": w, "task": t, "action": action,
                         "command": job.command()})
        lines = [f"{len(jobs)} jobs from {jobs_path}" + (f" on {scheduler}" if scheduler else
                                                       f" on a local cluster of {workers or _local_workers()} workers")]
        lines += [f"  {p['action']:>15}  {p['job']} -> {p['outputs'][0]}  [task {p['task']}"
                  + (f", {p['worker']}]" if p["worker"] else "]") for p in rows]
        emit({"jobs": rows, "count": len(jobs), "refused": refusal}, as_json, False, lines)
        if refusal:  # what the real run would answer
            raise BadInputError(refusal)
        return

    try:
        import distributed  # noqa: F401
    except ImportError:
        raise HmcError(INSTALL_HINT) from None

    # a progress bar on a terminal only: redirected, stderr gets one line per failed job and nothing else
    tty = bool(getattr(sys.stderr, "isatty", lambda: False)())
    bar = None
    if not (quiet or as_json) and tty:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="batch", unit="job", file=sys.stderr, dynamic_ncols=True)

    def progress(res):
        if res.status == "failed" and not as_json:
            line = f"failed: {res.job.label} ({res.job.entry}): {res.error}"
            if bar is not None:
                bar.write(line, file=sys.stderr)
            else:
                click.echo(line, err=True)
        if bar is not None:
            bar.update(1)

    quiet_logs = _QuietDistributedLogs()
    try:
        with quiet_logs:
            results = run_jobs(jobs, None, scheduler=scheduler, workers=workers, retries=retries, resume=resume,
                               overwrite=overwrite, progress=progress, connect_timeout=connect_timeout,
                               worker_timeout=worker_timeout, job_timeout=job_timeout)
    finally:
        if bar is not None:
            bar.close()
    total = time.perf_counter() - t_start
    counts = {s: sum(r.status == s for r in results) for s in ("done", "skipped", "failed")}
    summary = {"jobs": len(results), **counts, "seconds": round(total, 3),
               "results": [r.to_dict() for r in results]}
    line = (f"{len(results)} jobs: {counts['done']} done, {counts['skipped']} skipped (current), "
            f"{counts['failed']} failed in {total:.1f} s")
    emit(summary, as_json, quiet or bool(counts["failed"]), [line])
    if counts["failed"]:
        first = next(r for r in results if r.status == "failed")
        raise HmcError(f"{line}; first: {first.job.label}: {first.error}")


class _QuietDistributedLogs:
    """Dask's own log lines (a lost worker, a closed comm) held back to errors while the batch runs:
    every outcome is reported as the batch's own one-line results."""

    def __enter__(self):
        self.logger = logging.getLogger("distributed")
        self.level = self.logger.level
        if self.logger.getEffectiveLevel() < logging.ERROR:
            self.logger.setLevel(logging.ERROR)
        return self

    def __exit__(self, *exc):
        self.logger.setLevel(self.level)
        return False


def _local_workers() -> int:
    from ..batching import default_workers

    return default_workers()
