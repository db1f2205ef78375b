"""Scoped torch process state: thread count, random generators and the deterministic-
algorithms flag are set for a block and restored after it, so that constructing or running
a detector, or training one, changes nothing behind the caller's back."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with torch's intra-op thread count at ``n`` (``None`` or 0: as it is),
    then put the previous count back."""
    import torch

    before = torch.get_num_threads()
    if n and int(n) != before:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


@contextmanager
def seeded_torch(seed: int, threads: int | None) -> Iterator[None]:
    """Run the block as a deterministic training needs it: torch's global generator seeded
    with ``seed`` (forked, so the caller's generator state comes back unchanged),
    deterministic algorithms on, ``threads`` intra-op threads; all restored after."""
    import torch

    det, warn_only = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    with torch.random.fork_rng(devices=[]), torch_threads(threads):
        torch.manual_seed(seed)
        torch.use_deterministic_algorithms(True)
        try:
            yield
        finally:
            torch.use_deterministic_algorithms(det, warn_only=warn_only)
