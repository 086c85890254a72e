"""Run one function over many cases on a dask.distributed cluster, resumably.

>>> records = run_sweep(evaluate_case, cases, results_path="out/results.jsonl")  # doctest: +SKIP

Each case (a JSON-serialisable dict) is identified by its key, the SHA-256 of its canonical JSON
(:func:`opsim.calibration.cache.key_hash`). As cases finish, in whatever order, one JSON object
per case is appended to ``results_path`` (JSON Lines) and flushed to disk at once::

    {"key": "…", "case": {…}, "status": "ok", "result": …, "seconds": 1.23}
    {"key": "…", "case": {…}, "status": "error", "error": "ValueError: …", "traceback": "…"}

so a sweep that is interrupted (Ctrl-C, a crashed worker, a lost scheduler) keeps every result
already done, and running it again with the same ``results_path`` computes only the rest:
cases with an ``"ok"`` record are skipped; cases that failed are tried again unless
``retry_failed=False``. A case that raises is recorded with its error and does not stop the
others. The records are returned in the order of ``cases``.

Cluster: by default a :class:`distributed.LocalCluster` of single-threaded worker processes is
started for the sweep and closed after it; ``scheduler="tcp://HOST:PORT"`` uses an existing
cluster instead (its workers must be able to import ``func``; started e.g. with
``dask scheduler`` and ``dask worker tcp://HOST:8786 --nthreads 1``).
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable

from .cache import key_hash, to_json_value

__all__ = ["run_sweep", "read_records", "default_workers"]

#: Seconds to wait for an existing scheduler before giving up.
CONNECT_TIMEOUT = 5.0


def default_workers(n_cases: int) -> int:
    """One worker per usable CPU core, but no more than there are cases."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, n_cases))


def _run_case(func: Callable, case: Any, key: str, kwargs: dict) -> dict:
    """Runs on a worker: ``func(case, **kwargs)`` as a record; exceptions become error records
    (so that the traceback is the worker's, and one bad case is not retried by dask)."""
    t0 = time.perf_counter()
    try:
        result = to_json_value(func(case, **kwargs))
    except Exception as exc:
        return {
            "key": key,
            "case": case,
            "status": "error",
            "error": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(),
            "seconds": time.perf_counter() - t0,
        }
    return {
        "key": key,
        "case": case,
        "status": "ok",
        "result": result,
        "seconds": time.perf_counter() - t0,
    }


def read_records(path: str | os.PathLike) -> dict[str, dict]:
    """The records of a results file by key (the last one wins); lines that are not complete
    JSON records (e.g. a line cut short by a crash) are ignored. Empty if there is no file."""
    out: dict[str, dict] = {}
    try:
        fh = open(path, encoding="utf-8")
    except FileNotFoundError:
        return out
    with fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if isinstance(rec, dict) and isinstance(rec.get("key"), str) and "status" in rec:
                out[rec["key"]] = rec
    return out


def _open_for_append(path: Path):
    """Open the results file for appending, starting on a fresh line if the last one was cut."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fh = open(path, "a+b")
    fh.seek(0, os.SEEK_END)
    if fh.tell() > 0:
        fh.seek(-1, os.SEEK_END)
        if fh.read(1) != b"\n":
            fh.write(b"\n")
    return fh


def _append_record(fh, record: dict) -> None:
    """One JSON line, flushed and synced so that it survives an interruption right after."""
    fh.write((json.dumps(record, sort_keys=True) + "\n").encode("utf-8"))
    fh.flush()
    os.fsync(fh.fileno())


def _error_record(key: str, case: Any, exc: BaseException) -> dict:
    return {
        "key": key,
        "case": case,
        "status": "error",
        "error": f"{type(exc).__name__}: {exc}",
        "traceback": "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)),
    }


def _connect(scheduler: str, timeout: float):
    from distributed import Client

    address = scheduler.strip()
    if not address:
        raise ValueError("scheduler: empty address; omit --scheduler to start a local cluster")
    try:
        return Client(address, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ValueError(
            f"scheduler: cannot reach the dask scheduler at {address!r} within {timeout:g} s "
            f"({type(exc).__name__}: {exc}); check that it is running and the address is "
            f"right, or omit --scheduler to run on a local cluster"
        ) from None


def run_sweep(
    func: Callable,
    cases: Iterable[Any],
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    results_path: str | os.PathLike,
    progress: bool = True,
    func_kwargs: dict | None = None,
    retry_failed: bool = True,
    connect_timeout: float = CONNECT_TIMEOUT,
) -> list[dict]:
    """``func(case, **func_kwargs)`` for every case, on a dask cluster; see the module docstring.

    Parameters
    ----------
    func:
        a picklable function (defined at the top level of an importable module) of one case;
        it must return something JSON-serialisable.
    cases:
        JSON-serialisable cases, usually dicts; duplicates are computed once.
    scheduler:
        address of an existing dask scheduler (``tcp://HOST:PORT``); default: start a
        ``LocalCluster`` of ``workers`` single-threaded processes for this sweep.
    workers:
        processes of the local cluster (default: one per core, at most one per case);
        not allowed together with ``scheduler``.
    results_path:
        the JSON Lines file the records are appended to, and resumed from.
    progress:
        a tqdm progress bar on stderr.
    retry_failed:
        compute again the cases whose record in ``results_path`` is an error (default).
    connect_timeout:
        seconds to wait for ``scheduler``; ValueError when it cannot be reached.

    Returns
    -------
    One record per case, in the order of ``cases`` (see the module docstring).
    """
    cases = [to_json_value(c) for c in cases]
    kwargs = dict(func_kwargs or {})
    if scheduler is not None and workers is not None:
        raise ValueError("workers: applies to the local cluster only, not with a scheduler")
    if workers is not None and (
        isinstance(workers, bool) or int(workers) != workers or workers < 1
    ):
        raise ValueError(f"workers: expected a positive integer, got {workers!r}")
    if not callable(func):
        raise ValueError(f"func: expected a callable, got {func!r}")
    results_path = Path(results_path)

    keys = [key_hash(c) for c in cases]
    done = read_records(results_path)
    if retry_failed:
        done = {k: r for k, r in done.items() if r.get("status") == "ok"}
    todo: dict[str, Any] = {}
    for k, c in zip(keys, cases):
        if k not in done and k not in todo:
            todo[k] = c

    if todo:
        _compute(
            func,
            todo,
            kwargs,
            done,
            results_path,
            scheduler=scheduler,
            workers=workers,
            progress=progress,
            n_total=len(set(keys)),
            connect_timeout=connect_timeout,
        )
    return [done[k] for k in keys]


def _compute(
    func,
    todo,
    kwargs,
    done,
    results_path,
    *,
    scheduler,
    workers,
    progress,
    n_total,
    connect_timeout,
) -> None:
    from distributed import as_completed
    from tqdm import tqdm

    cluster = None
    if scheduler is not None:
        client = _connect(scheduler, connect_timeout)
    else:
        from distributed import Client, LocalCluster

        cluster = LocalCluster(
            n_workers=workers or default_workers(len(todo)),
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
        )
        try:
            client = Client(cluster, set_as_default=False)
        except BaseException:
            cluster.close()
            raise
    futures = {}
    bar = tqdm(
        total=n_total,
        initial=n_total - len(todo),
        file=sys.stderr,
        disable=not progress,
        unit="case",
        desc="sweep",
        dynamic_ncols=True,
    )
    try:
        with _open_for_append(results_path) as fh:
            for key, case in todo.items():
                # a fresh task key per submission: never collides with a cancelled task of an
                # earlier sweep on the same scheduler
                task = f"case-{key[:16]}-{uuid.uuid4().hex[:8]}"
                fut = client.submit(_run_case, func, case, key, kwargs, key=task, retries=0)
                futures[fut] = (key, case)
            for fut in as_completed(list(futures), loop=client.loop):
                key, case = futures[fut]
                try:
                    record = fut.result()
                except Exception as exc:  # the worker died, the task could not be unpickled…
                    record = _error_record(key, case, exc)
                done[key] = record
                _append_record(fh, record)
                fut.release()
                bar.update(1)
                if record["status"] != "ok":
                    bar.write(
                        f"case failed: {json.dumps(case)}: {record['error']}", file=sys.stderr
                    )
    finally:
        bar.close()
        pending = [f for f in futures if not f.done()]
        if pending:
            client.cancel(pending)
        client.close()
        if cluster is not None:
            cluster.close()
