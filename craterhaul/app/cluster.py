"""The Dask cluster that campaigns and `optimize --scheduler` spread their runs over.

A `LocalCluster` of worker processes with one thread each by default (a run is single-threaded
Python and native code; threads would share one GIL), or the scheduler of a cluster of machines
named `tcp://HOST:PORT`, whose workers were started with `dask worker tcp://HOST:PORT`.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from urllib.parse import urlsplit

from craterhaul.errors import UserError

CONNECT_TIMEOUT_S = 20.0
WORKERS_TIMEOUT_S = 60.0


def check_scheduler_address(address: str) -> str:
    """`address` if it is tcp://HOST:PORT, else a one-line UserError naming it."""
    try:
        parts = urlsplit(address)
        port = parts.port
    except ValueError:
        port = None
        parts = None
    if parts is None or parts.scheme != "tcp" or not parts.hostname or port is None or not 0 < port < 65536 \
            or parts.path not in ("", "/"):
        raise UserError(f"--scheduler {address}: must be tcp://HOST:PORT (a Dask scheduler's address)")
    return address


def default_workers() -> int:
    return max(1, os.cpu_count() or 1)


def cluster_threads(client) -> int:
    """Threads over every worker of the cluster: how many runs it does at once."""
    workers = client.scheduler_info(n_workers=-1)["workers"]
    return sum(int(worker.get("nthreads", 1)) for worker in workers.values())


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None) -> Iterator:
    """A connected `distributed.Client`: to `scheduler` (tcp://HOST:PORT) once a worker has joined, or to a
    `LocalCluster` of `workers` processes (one thread each) started here and stopped on leaving."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        check_scheduler_address(scheduler)
        try:
            client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        except (OSError, TimeoutError) as error:
            raise UserError(f"--scheduler {scheduler}: cannot connect ({' '.join(str(error).split())[:160]})") from None
        try:
            try:
                client.wait_for_workers(1, timeout=WORKERS_TIMEOUT_S)
            except TimeoutError:
                raise UserError(f"--scheduler {scheduler}: no worker joined within {WORKERS_TIMEOUT_S:.0f} s "
                                f"(start some with `dask worker {scheduler} --nthreads 1`)") from None
            yield client
        finally:
            client.close()
        return
    count = workers or default_workers()
    import dask

    # The scheduler's HTTP routes on a free port of loopback (its default 8787 would clash between campaigns);
    # no memory limit (a run is small, and the default share of RAM per worker pauses workers on a loaded machine).
    # No statistical profiler in the workers (the nannies hand them this config): it samples the running task's
    # stack every 10 ms under the GIL, and a campaign never reads the profiles (an idle worker: 2.7% of a core
    # with it off, 5% on, more beside a busy task). Dask's own log is kept off the terminal below CRITICAL: a
    # stopped campaign's workers, still beating while the scheduler closed, each printed a heartbeat traceback;
    # what matters to a campaign (a run that raised, a worker that died) reaches it through its futures.
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        cluster = LocalCluster(n_workers=count, threads_per_worker=1, processes=True,
                               dashboard_address="127.0.0.1:0", memory_limit=0, silence_logs=logging.CRITICAL,
                               scheduler_port=0, host="127.0.0.1")
    try:
        with Client(cluster) as client:
            yield client
    finally:
        cluster.close()
