"""`dlo-data ingest --ray`: one Ray task per recording, outcomes consumed in recording order.

`read_recording` is a pure function of (recording, options): a task retried after a worker died
gives the same outcome, and ordering by recording index keeps episode ids independent of which
worker finished first. The driver alone writes, as in a single-process ingest.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

from dlo_data.distributed.ray_generate import init_ray
from dlo_data.inflight import in_order


def ray_outcomes(
    recordings: list[Any], options: Any, address: str | None = "local", max_inflight: int = 0
) -> Iterator[Any]:
    """Yield `RecordingOutcome`s in recording order; bounded number of tasks in flight."""
    from dlo_data.ingest.pipeline import read_recording

    ray = init_ray(address)
    task = ray.remote(max_retries=3, num_cpus=1)(read_recording)
    limit = max_inflight or max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
    yield from in_order(recordings, lambda rec: task.remote(rec, options), ray.get, limit)


def ray_executor(address: str | None = "local") -> Callable[[list[Any], Any], Iterator[Any]]:
    """An `executor` for `dlo_data.ingest.pipeline.ingest`: recordings read as Ray tasks."""
    return lambda recordings, options: ray_outcomes(recordings, options, address)
