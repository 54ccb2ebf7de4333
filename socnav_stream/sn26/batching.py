"""Grouping episodes of similar length so padding wastes little GRU work."""

from __future__ import annotations

from collections.abc import Sequence


def buckets(lengths: Sequence[int], max_batch: int = 32, max_ratio: float = 1.25) -> list[list[int]]:
    """Indices grouped by sorted length: a group closes at `max_batch` items or when the longest would
    exceed `max_ratio` × the shortest (so at most ~20 % of the padded steps are padding)."""
    order = sorted(range(len(lengths)), key=lambda i: lengths[i])
    groups: list[list[int]] = []
    for i in order:
        if groups and len(groups[-1]) < max_batch and lengths[i] <= max_ratio * max(1, lengths[groups[-1][0]]):
            groups[-1].append(i)
        else:
            groups.append([i])
    return groups
