"""Thread policy: how many CPU threads torch uses, and how its OpenMP threads wait.

Why: torch's CPU kernels run on OpenMP threads that, by default, spin at the barrier after
every operation. A fit is thousands of small operations, so when another process holds one
of the cores (a browser, a second job, a Ray worker beside this one) the thread that was
descheduled makes the others spin for a whole time slice at each barrier: ``bench_hard`` took
617 ms instead of 15 ms, and 40 OMR fits ran 40x slower (issue 16). Two rules fix it:

* **passive waiting**: ``OMP_WAIT_POLICY=PASSIVE`` (unless already set) puts waiting threads
  to sleep instead of spinning. OpenMP reads it once, when torch loads it, so it is set when
  ``everybody`` is imported, which must happen before ``import torch`` for it to apply (the
  ``everybody`` command does this; a script can also export the variable itself);
* **no more threads than CPUs we may use**: the count is the CPUs in this process's
  affinity mask (``os.sched_getaffinity``: taskset, cpusets, Slurm, Kubernetes cpusets),
  capped by the cgroup CPU quota (cgroup v2 ``cpu.max``, v1 ``cpu.cfs_quota_us`` /
  ``cpu.cfs_period_us``: Docker ``--cpus``, Kubernetes limits), rounded down, at least 1.
  torch's own default counts the host's cores and ignores quotas.

``apply_defaults()`` (called by ``import everybody``) sets ``OMP_WAIT_POLICY`` and, unless the
user set it, ``OMP_NUM_THREADS`` to that count (torch reads it when imported later), and
lowers torch's thread count to it if torch is already imported. ``configure_threads(n)``
(the ``--threads N`` option) sets an explicit count; ``EVERYBODY_THREADS=N`` does the same
from the environment. Workers of a process pool should run with ``configure_threads(1)``.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

_CGROUP_ROOT = Path("/sys/fs/cgroup")


def _cgroup_paths() -> list[tuple[str, str]]:
    """(controllers, path) of this process's cgroups, from /proc/self/cgroup."""
    try:
        lines = Path("/proc/self/cgroup").read_text().splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) == 3:
            out.append((parts[1], parts[2]))
    return out


def _quota_v2(rel: str) -> float | None:
    """Smallest cpu.max quota (in CPUs) from this cgroup up to the root, None if unlimited."""
    best = None
    d = _CGROUP_ROOT / rel.lstrip("/")
    while True:
        try:
            quota, period = (d / "cpu.max").read_text().split()[:2]
            if quota != "max" and float(period) > 0:
                q = float(quota) / float(period)
                best = q if best is None else min(best, q)
        except (OSError, ValueError):
            pass
        if d == _CGROUP_ROOT or d.parent == d:
            return best
        d = d.parent


def _quota_v1(rel: str) -> float | None:
    best = None
    for mount in ("cpu", "cpu,cpuacct", "cpuacct,cpu"):
        base = _CGROUP_ROOT / mount
        if not base.is_dir():
            continue
        d = base / rel.lstrip("/")
        while True:
            try:
                quota = int((d / "cpu.cfs_quota_us").read_text())
                period = int((d / "cpu.cfs_period_us").read_text())
                if quota > 0 and period > 0:
                    q = quota / period
                    best = q if best is None else min(best, q)
            except (OSError, ValueError):
                pass
            if d == base or d.parent == d:
                break
            d = d.parent
    return best


def cgroup_cpu_limit() -> float | None:
    """The CPU quota of this process's cgroup (v2 or v1) in CPUs, None when unlimited or unknown.

    Inside a container the cgroup path in /proc/self/cgroup may be the host's while the
    container sees its own cgroup at the mount root, so both are read (the smaller wins)."""
    limits = []
    for controllers, rel in _cgroup_paths():
        if controllers == "":  # cgroup v2 unified hierarchy
            limits += [_quota_v2(rel), _quota_v2("/")]
        elif "cpu" in controllers.split(","):
            limits += [_quota_v1(rel), _quota_v1("/")]
    limits = [q for q in limits if q is not None]
    return min(limits) if limits else None


def available_cpus() -> int:
    """CPUs this process may use: its affinity mask, capped by the cgroup quota (rounded
    down; at least 1)."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    quota = cgroup_cpu_limit()
    if quota is not None:
        n = min(n, max(1, math.floor(quota + 1e-9)))
    return max(1, n)


def _env_threads() -> int | None:
    raw = os.environ.get("EVERYBODY_THREADS", "").strip()
    if not raw:
        return None
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"EVERYBODY_THREADS: expected a positive integer, got {raw!r}") from None
    if n < 1:
        raise ValueError(f"EVERYBODY_THREADS: expected a positive integer, got {raw!r}")
    return n


def apply_defaults() -> int:
    """The import-time policy (see the module notes); returns the thread count chosen."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    explicit = _env_threads()
    if explicit is not None:
        return configure_threads(explicit)
    n = available_cpus()
    if "OMP_NUM_THREADS" in os.environ:  # the user's choice stands
        raw = os.environ["OMP_NUM_THREADS"].split(",")[0].strip()
        return int(raw) if raw.isdigit() and int(raw) > 0 else n
    os.environ["OMP_NUM_THREADS"] = str(n)
    torch = sys.modules.get("torch")
    if torch is not None and hasattr(torch, "get_num_threads") and torch.get_num_threads() > n:
        torch.set_num_threads(n)  # imported before us with more threads than we may use
    return n


def configure_threads(n: int | None = None) -> int:
    """Use ``n`` CPU threads (None: ``EVERYBODY_THREADS`` or ``available_cpus()``); returns it.

    Sets ``OMP_NUM_THREADS`` (for torch if it is imported later, and for child processes),
    ``torch.set_num_threads`` if torch is imported, and ``OMP_WAIT_POLICY=PASSIVE`` unless set
    (effective only before torch is first imported)."""
    if n is None:
        n = _env_threads() or available_cpus()
    n = int(n)
    if n < 1:
        raise ValueError(f"threads: expected a positive integer, got {n}")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    os.environ["OMP_NUM_THREADS"] = str(n)
    torch = sys.modules.get("torch")
    if torch is not None and hasattr(torch, "set_num_threads"):
        torch.set_num_threads(n)
    return n
