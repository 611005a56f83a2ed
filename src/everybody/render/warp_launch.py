"""Launching warp kernels on torch tensors: module loading, zero-copy arrays, CPU thread pools.

Shared by the fused soft-mask kernels (``soft_kernel``) and the z-buffer kernels
(``hard_kernel``). Every kernel launched through :func:`launch` takes, as its last argument,
``first``: the offset of its thread ids (a CPU launch may be cut into ranges of threads).
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import torch
import warp as wp

if wp.config.log_level == wp.LOG_INFO:  # warp's default: no banner or module-load lines on stdout
    wp.config.log_level = wp.LOG_WARNING

_LOAD_LOCK = threading.Lock()
_LOADED: set[tuple[str, str]] = set()
_POOL: list = [None, 0]  # a thread pool for CPU launches, and its size


def device_name(t: torch.Tensor) -> str:
    """warp's name for the device of ``t``: 'cpu' or 'cuda:N'."""
    return "cpu" if t.device.type == "cpu" else f"cuda:{t.device.index or 0}"


def load(module: str, device: str = "cpu") -> None:
    """Compile (first time on this machine) or load (from warp's kernel cache) the kernels of
    the Python module named ``module`` for ``device``."""
    with _LOAD_LOCK:
        if (module, device) not in _LOADED:
            wp.load_module(sys.modules[module], device=device)
            _LOADED.add((module, device))


def arr(t: torch.Tensor, dtype=None):
    """A zero-copy warp view of a contiguous tensor (no gradient tracking)."""
    return wp.from_torch(t, dtype=dtype, requires_grad=False, return_ctype=True)


def _pool(n: int) -> ThreadPoolExecutor:
    if _POOL[1] != n:
        if _POOL[0] is not None:
            _POOL[0].shutdown(wait=False)
        _POOL[0], _POOL[1] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="warp-launch"), n
    return _POOL[0]


def launch(kernel, dim: int, inputs: list, dev: torch.device, ranges: Sequence[tuple[int, int]] | None = None) -> None:
    """Launch ``kernel`` over threads [0, dim) (its last argument, ``first``, offsets them).

    On the CPU warp runs a launch on one thread; ``ranges`` [(first, count), ...] of threads
    that touch disjoint memory are then run concurrently on a pool of that many Python threads
    (warp releases the GIL while a kernel runs). CUDA: one launch on torch's current stream."""
    if dev.type != "cpu":
        wp.launch(kernel, dim=dim, inputs=[*inputs, 0], device=wp.device_from_torch(dev), stream=wp.stream_from_torch(dev))
        return
    if not ranges or len(ranges) < 2:
        wp.launch(kernel, dim=dim, inputs=[*inputs, 0], device="cpu")
        return
    futures = [_pool(len(ranges)).submit(wp.launch, kernel, dim=n, inputs=[*inputs, f0], device="cpu") for f0, n in ranges]
    for fut in futures:
        fut.result()


def even(total: int, parts: int) -> list[tuple[int, int]]:
    """[(first, count)] cutting range(total) into ``parts`` near-equal pieces."""
    cuts = [total * i // parts for i in range(parts + 1)]
    return [(a, b - a) for a, b in zip(cuts[:-1], cuts[1:], strict=True) if b > a]


__all__ = ["arr", "device_name", "even", "launch", "load"]
