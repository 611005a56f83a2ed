"""Per-item random streams: item i of a split draws everything from its own generator.

Item ``index`` of ``split`` is seeded from blake2b(seed, split, index), so streams of different
splits never overlap and an item's random parameters do not depend on n or on the chunk it is
computed in. The order of the draws (pose rounds, camera, occluders, noise, appearance) is part
of a dataset's identity: see "Reproducibility" in the ``everybody.synth`` docstring.
"""

from __future__ import annotations

import hashlib

import torch
from torch import Tensor

__all__ = ["item_seed", "Streams"]


def item_seed(seed: int, split: str, index: int) -> int:
    """63-bit seed of item ``index`` of ``split`` (blake2b of the three; streams never collide)."""
    h = hashlib.blake2b(f"everybody-synth/v1/{int(seed)}/{split}/{int(index)}".encode(), digest_size=8)
    return int.from_bytes(h.digest(), "little") & ((1 << 63) - 1)


class Streams:
    """One torch.Generator per item; ``uniform(idx, shape)`` stacks draws of items ``idx``."""

    def __init__(self, seeds: list[int]) -> None:
        self.gens = [torch.Generator().manual_seed(s) for s in seeds]

    def uniform(self, idx: Tensor, shape: tuple[int, ...]) -> Tensor:
        out = torch.empty(len(idx), *shape)
        for row, i in enumerate(idx.tolist()):
            torch.rand(shape, generator=self.gens[int(i)], out=out[row])
        return out

    def normal(self, idx: Tensor, shape: tuple[int, ...]) -> Tensor:
        out = torch.empty(len(idx), *shape)
        for row, i in enumerate(idx.tolist()):
            torch.randn(shape, generator=self.gens[int(i)], out=out[row])
        return out

    def all(self) -> Tensor:
        return torch.arange(len(self.gens))
