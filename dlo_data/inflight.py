"""Run jobs on any pool with a bounded number in flight, results yielded in submission order.

Ingest reads recordings on a process pool or on Ray; both need the same thing: keep the pool
busy, never hold more than `limit` unconsumed results (bounded memory), and hand results back in
input order so episode ids do not depend on which worker finished first.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

Item = TypeVar("Item")
Handle = TypeVar("Handle")
Result = TypeVar("Result")


def in_order(
    items: Iterable[Item], submit: Callable[[Item], Handle], result: Callable[[Handle], Result],
    limit: int,
) -> Iterator[Result]:
    """`result(submit(x))` for each x, in order, with at most `limit` (>= 1) submitted ahead."""
    pending: deque[Handle] = deque()
    todo = iter(items)
    for x in todo:
        pending.append(submit(x))
        if len(pending) >= max(1, limit):
            break
    while pending:
        yield result(pending.popleft())
        nxt = next(todo, _END)
        if nxt is not _END:
            pending.append(submit(nxt))  # type: ignore[arg-type]


_END = object()
