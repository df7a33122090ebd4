"""Distributed rendering on Dask (``pip install 'isomitsuba[dask]'``; docs/distributed.md).

- :mod:`.cluster`: a LocalCluster or a running scheduler, as a context manager;
- :mod:`.sweep`: many frames of one scene (parameter ranges, sensors, turntables), one
  task per frame, each worker loading the scene once;
- :mod:`.worker`: what a worker process keeps between tasks.

Nothing here schedules, transports or retries by itself: dask.distributed does.
"""

from .cluster import ClusterError, connect, parse_cluster
from .sweep import Frame, SweepResult, plan, sweep

__all__ = ["connect", "parse_cluster", "ClusterError", "sweep", "plan", "Frame",
           "SweepResult"]
