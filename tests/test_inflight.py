"""in_order: results in submission order whatever the finishing order, never over the bound."""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor

from dlo_data.inflight import in_order


def test_results_come_in_order_with_a_bounded_number_in_flight() -> None:
    submitted, consumed = [], []

    def slow_first(x: int) -> int:
        time.sleep(0.05 if x == 0 else 0.0)  # the first job finishes last
        return x * x

    with ThreadPoolExecutor(4) as pool:
        def submit(x: int) -> Future[int]:
            submitted.append(x)
            assert len(submitted) - len(consumed) <= 3  # never more than `limit` unconsumed
            return pool.submit(slow_first, x)

        for r in in_order(range(10), submit, Future.result, 3):
            consumed.append(r)
    assert consumed == [x * x for x in range(10)] and submitted == list(range(10))


def test_an_empty_input_submits_nothing() -> None:
    assert list(in_order([], lambda x: 1 / 0, lambda h: h, 2)) == []
