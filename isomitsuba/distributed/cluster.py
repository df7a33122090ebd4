"""Connecting to a Dask cluster: a ``LocalCluster`` on this machine, or a running scheduler.

Cluster specifications (``--cluster`` on the command line, ``cluster=`` in Python):

- ``"local"``: a :class:`distributed.LocalCluster` of one worker process per CPU core,
  one thread each (Dr.Jit parallelises inside a worker; see ``docs/distributed.md``);
- ``"local:N"``: the same with ``N`` worker processes;
- ``"tcp://host:port"`` (or ``tls://``, ``ws://``...): the scheduler of a cluster
  started elsewhere (``dask scheduler`` + ``dask worker``, dask-jobqueue, Kubernetes);
- a :class:`distributed.Client` (Python only): used as is, not closed.

:func:`connect` is a context manager: a cluster it started is closed on exit, whatever
happens inside. This module holds no scheduling, transport or retry logic of its own:
all of that is dask.distributed's.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import warnings

from ..errors import IsoError

#: Seconds to wait for a remote scheduler before giving up.
CONNECT_TIMEOUT = 10
#: Seconds to wait for a LocalCluster's workers to start.
START_TIMEOUT = 120
#: How long a LocalCluster's scheduler keeps a task no live worker may run.
NO_WORKERS_TIMEOUT = "60s"
SPEC_FORMS = "'local', 'local:N' (N worker processes) or a scheduler address such as " \
             "'tcp://host:8786'"


class ClusterError(IsoError):
    """The cluster could not be reached or started, or lost what a job needed."""


def parse_cluster(spec) -> tuple[str, int | str | None]:
    """``("local", n_workers or None)`` or ``("remote", address)`` from a specification."""
    text = "local" if spec is None else str(spec).strip()
    if text == "local":
        return "local", None
    m = re.fullmatch(r"local:(\d+)", text)
    if m:
        n = int(m.group(1))
        if n < 1:
            raise ClusterError(f"--cluster local:N needs N >= 1 workers, got {text!r}")
        return "local", n
    if re.fullmatch(r"[a-z]+://[^\s/]+(:\d+)?/?", text):
        return "remote", text
    raise ClusterError(f"invalid cluster {text!r}: expected {SPEC_FORMS}")


def _require_distributed():
    try:
        import distributed
    except ImportError as e:
        raise ImportError(f"distributed rendering needs dask.distributed ({e}); install the "
                          f"extra: pip install 'isomitsuba[dask]'") from e
    return distributed


@contextlib.contextmanager
def connect(cluster=None, *, memory_limit="auto", threads_per_worker=1,
            timeout=CONNECT_TIMEOUT):
    """Yield a :class:`distributed.Client` for ``cluster`` (see the module docstring).

    ``memory_limit`` (bytes or a string such as ``"700MiB"``) and ``threads_per_worker``
    apply to a LocalCluster's workers only. A remote scheduler that does not answer
    within ``timeout`` seconds raises :class:`ClusterError` naming the address.
    """
    distributed = _require_distributed()
    import dask
    if isinstance(cluster, distributed.Client):
        yield cluster
        return
    kind, arg = parse_cluster(cluster)
    if kind == "remote":
        try:
            client = distributed.Client(arg, timeout=timeout)
        except (OSError, TimeoutError) as e:
            raise ClusterError(
                f"cannot reach the Dask scheduler at {arg} within {timeout} s ({e}); "
                f"start one (dask scheduler; dask worker {arg}) or use --cluster "
                f"local:N") from None
        try:
            yield client
        finally:
            client.close()
        return
    n_workers = arg or os.cpu_count() or 1
    # A task pinned to a worker that died (a brick's trace, see bricks.py) fails after
    # this long instead of waiting for ever (the scheduler runs in this process)
    # (its HTTP server moves off a busy port 8787 with a warning: no dashboard is used)
    with dask.config.set({"distributed.scheduler.no-workers-timeout": NO_WORKERS_TIMEOUT}), \
            warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Port .* is already in use")
        local = distributed.LocalCluster(
            n_workers=n_workers, threads_per_worker=threads_per_worker, processes=True,
            memory_limit=memory_limit, dashboard_address=None,
            silence_logs=logging.CRITICAL)
    try:
        client = distributed.Client(local, timeout=timeout)
        try:
            client.wait_for_workers(n_workers, timeout=START_TIMEOUT)
            yield client
        finally:
            client.close()
    finally:
        local.close()
