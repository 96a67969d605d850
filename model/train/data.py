"""The order a training run sees a split's items in, and how a global batch is sharded.

The order is a pure function of (seed, position): item ``p`` of the run's endless stream is
``permutation(seed, epoch = p // N)[p % N]``, so the data position to resume from is just the step,
and the same global batch is split the same way whatever the number of processes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def epoch_permutation(num_items: int, seed: int, epoch: int) -> np.ndarray:
    """(N,) the item order of one epoch; independent of everything but (seed, epoch)."""
    return np.random.Generator(np.random.PCG64([seed, epoch])).permutation(num_items)


def total_steps(num_items: int, epochs: float, global_batch: int, steps: int | None) -> int:
    """``steps`` if given, else enough optimizer steps for ``epochs`` passes (the last one partial)."""
    return steps if steps is not None else max(1, math.ceil(epochs * num_items / global_batch))


@dataclass(frozen=True)
class Slot:
    """One sample of a global batch: its position in the run's stream and which item it is."""

    position: int  # global stream position (step * global_batch + offset)
    epoch: int
    index: int  # into the stage's item list


def global_batch(step: int, num_items: int, batch: int, seed: int) -> list[Slot]:
    """The ``batch`` slots of optimizer step ``step``."""
    slots = []
    cache: dict[int, np.ndarray] = {}
    for position in range(step * batch, (step + 1) * batch):
        epoch = position // num_items
        if epoch not in cache:
            cache[epoch] = epoch_permutation(num_items, seed, epoch)
        slots.append(Slot(position, epoch, int(cache[epoch][position % num_items])))
    return slots


def shard(slots: list[Slot], rank: int, world_size: int) -> list[Slot]:
    """This process's share of a global batch, strided like ``DistributedSampler``."""
    if len(slots) % world_size:
        raise ValueError(f"a global batch of {len(slots)} does not split over {world_size} processes")
    return slots[rank::world_size]
