"""Mesh labels at dataset scale on Ray: a pool cut into shards, fitted by Ray tasks, committed by the driver.

``fit_pool_ray(POOL, OUT, cfg, RayConfig(workers=N))`` writes the fit directory that
``everybody.fit.run.fit_dataset`` writes (FORMAT.md ``OUT/fits/<stem>.npz`` + ``summary.json``:
the same settings, fingerprints, statuses and per-item losses), with the work spread over Ray:

* the **driver** reads the pool, fingerprints every item as ``fit_dataset`` does, skips the items
  already fitted with an unchanged fingerprint (failed ones are retried unless
  ``retry_failed=False``) and groups the rest by a fixed grid of ``batch_size`` pool items: on a
  fresh pool these are the batches ``fit_dataset`` fits, and a resumed shard holds the items it
  held before (the driver commits whole shards). This matters: an OMR fit can depend on its batch
  and on the thread count beyond float noise (one test item moves by 0.1 m between a batch of 1
  and of 3), so labels equal the single-process ones item for item at equal batches and threads;
* a Ray **task** (``num_cpus=threads_per_worker``, one torch thread by default) fits one shard with
  the single-process code (batching, per-item isolation, plausibility checks) and *returns* the
  results (arrays and summary entries) instead of writing them. A worker process keeps the pool,
  the regressor and the body model loaded between its tasks;
* the driver alone **writes**: each item's npz atomically, then its summary entry; summary.json is
  rewritten atomically after a shard completes, at most every ``flush_interval_s`` seconds and
  never more often than keeps the rewrites under about 10 % of the driver's time.

Exactly once. A task's result is committed once: ``ray.get`` returns one result even when Ray re-ran
the task because its worker process died (``max_retries``). A shard whose worker died on every try
is split into one-item shards, so that an item that kills its worker fails alone; a shard that
failed for good records its items as "failed" (a rerun retries them). When the driver dies, the
results not yet in summary.json are redone by the rerun (their npz are overwritten atomically):
nothing is lost and nothing is counted twice. ``fits/.lock`` refuses a second driver of ``OUT``.

Ray. ``RayConfig.address=None`` starts a private local instance (``address="local"``, no dashboard
UI, ``num_cpus = workers x threads_per_worker``, workers at nice 0 rather than Ray's 15) and stops
it at the end; an address (``"auto"``,
``"HOST:6379"``, ``"ray://HOST:10001"``) joins an existing cluster, on whose every node the pool
must be readable at the same path and ``everybody`` installed (results come back through Ray's
object store, so ``OUT`` needs to be on the driver only). A Ray session the caller already
initialised (``ray.is_initialized()``) is used as it is and left running.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import socket
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from everybody import regressor as reg
from everybody.data import DataError, Dataset, FitWriter
from everybody.data.layout import ANNOTATIONS
from everybody.fit.checks import check_item_inputs
from everybody.fit.config import FitConfig, validate_config
from everybody.fit.run import BatchRun, item_fingerprint, json_hash, load_chunk, regressor_hash
from everybody.fit.setup import FitModels, fit_objective, load_body_and_priors
from everybody.threads import available_cpus, configure_threads

__all__ = [
    "DISTRIBUTED_HINT",
    "INSTALL_HINT",
    "LabelEngineError",
    "MissingRay",
    "RayConfig",
    "ShardJob",
    "ShardResult",
    "fit_pool_ray",
    "fit_shard",
    "ray_available",
]

INSTALL_HINT = "pip install 'everybody[distributed]'"
DISTRIBUTED_HINT = f"{INSTALL_HINT} (Ray), then everybody label POOL --out OUT --workers N"


class MissingRay(ImportError):
    """Ray is not installed (the ``distributed`` extra)."""


class LabelEngineError(RuntimeError):
    """The Ray run cannot go on (its cluster died, or Ray refused to start); a rerun resumes."""


def ray_available() -> bool:
    """Whether Ray can be imported (without importing it)."""
    try:
        return importlib.util.find_spec("ray") is not None
    except (ValueError, ImportError):  # sys.modules["ray"] is None or has no spec
        return False


def _import_ray():
    try:
        import ray
    except ImportError as e:
        raise MissingRay(f"Ray is not installed ({e}); {DISTRIBUTED_HINT}") from None
    return ray


@dataclass
class RayConfig:
    """How ``fit_pool_ray`` uses Ray.

    workers: with a local instance, the workers started (each fits one shard at a time; None: the
    CPUs this process may use, ``everybody.threads.available_cpus``); on a cluster, the most shards
    running at once (None: the cluster's CPUs / ``threads_per_worker``). address: None for a
    private local instance, else an existing cluster's address. threads_per_worker: torch threads
    and Ray CPUs per task. max_retries: reruns of a shard whose worker process died.
    queue_per_worker: shards submitted ahead per worker (keeps workers busy while the driver
    commits). flush_interval_s: least seconds between summary.json rewrites. object_store_mb: the
    local instance's object store (None: 64 MB per worker, at least 256 MB).
    """

    workers: int | None = None
    address: str | None = None
    threads_per_worker: int = 1
    max_retries: int = 3
    queue_per_worker: int = 2
    flush_interval_s: float = 1.0
    object_store_mb: int | None = None

    def validate(self) -> None:
        """Raise ValueError naming the field for a value out of range."""
        for name, lo in (("workers", 1), ("threads_per_worker", 1), ("max_retries", 0), ("queue_per_worker", 1),
                         ("object_store_mb", 80)):  # fmt: skip
            v = getattr(self, name)
            if v is None and name in ("workers", "object_store_mb"):
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"RayConfig.{name} {v!r}: expected an integer >= {lo}")
        if not (isinstance(self.flush_interval_s, (int, float)) and 0 <= self.flush_interval_s < 3600):
            raise ValueError(f"RayConfig.flush_interval_s {self.flush_interval_s!r}: expected 0 to 3600 seconds")
        if self.address is not None and (not isinstance(self.address, str) or not self.address.strip()):
            raise ValueError(f"RayConfig.address {self.address!r}: expected a Ray address such as auto or HOST:6379")


# ----------------------------------------------------------------------------------------------
# Worker side
# ----------------------------------------------------------------------------------------------


@dataclass
class ShardJob:
    """One task's work: pool items (``indices`` with their ``stems`` and fingerprints ``prints``).

    ``pool_stamp`` (annotations.json size and mtime) keys the worker's cache of the loaded pool;
    ``net`` is ``[ObjectRef]`` of the regressor (in a list, so that Ray resolves it only when a
    worker has not loaded it yet)."""

    pool_dir: str
    pool_stamp: str
    indices: list[int]
    stems: list[str]
    prints: list[str]
    cfg: Any  # FitConfig
    settings_hash: str
    threads: int
    net: list


@dataclass
class ShardResult:
    """A task's answer: ``records`` = (kind "write" | "fail" | "note", stem, keyword arguments of the
    ``FitWriter`` method) in call order; wall ``seconds`` of the task, of which ``setup_s`` loading
    the pool, regressor and body (a worker's first task); ``started``: the task's start
    (``time.time()``); the worker's ``pid`` and ``host``."""

    records: list[tuple[str, str, dict[str, Any]]]
    seconds: float
    setup_s: float
    started: float
    pid: int
    host: str


class _Recorder:
    """Stands in for ``FitWriter`` in a worker: keeps the write / fail / note calls for the driver."""

    def __init__(self) -> None:
        self.records: list[tuple[str, str, dict[str, Any]]] = []

    def write(self, stem: str, **kw: Any) -> None:
        self.records.append(("write", stem, {k: _plain(v) for k, v in kw.items()}))

    def fail(self, stem: str, error: str | BaseException, seconds: float = 0.0, fingerprint: str | None = None) -> None:
        msg = f"{type(error).__name__}: {error}" if isinstance(error, BaseException) else str(error)
        self.records.append(("fail", stem, {"error": msg, "seconds": float(seconds), "fingerprint": fingerprint}))

    def note(self, stem: str, **fields: Any) -> None:
        self.records.append(("note", stem, dict(fields)))


def _plain(v: Any) -> Any:
    """torch tensors -> numpy arrays (cheap to send, no torch needed to read them); the rest as is."""
    if hasattr(v, "detach") and hasattr(v, "cpu"):
        return v.detach().cpu().numpy()
    return v


_WORKER: dict[tuple[str, str, str], tuple[Any, ...]] = {}  # one entry per worker process


def _worker_state(job: ShardJob) -> tuple[Any, ...]:
    """(dataset, regressor, body, full body, objective) for this job, loaded once per worker."""
    key = (job.pool_dir, job.pool_stamp, job.settings_hash)
    state = _WORKER.get(key)
    if state is None:
        _WORKER.clear()  # one pool and one setting at a time per worker process
        import ray

        cfg = job.cfg
        ds = Dataset(job.pool_dir)
        net = ray.get(job.net[0]).to("cpu").eval()
        body, full, pose_prior, shape_prior = load_body_and_priors(cfg, "cpu")
        objective = fit_objective(FitModels(body, full, pose_prior, shape_prior, net), cfg)
        state = _WORKER[key] = (ds, net, body, full, objective)
    return state


def fit_shard(job: ShardJob) -> ShardResult:
    """Fit one shard exactly as ``fit_dataset`` fits one batch; runs inside a Ray task (or anywhere
    Ray's object store is reachable). Never raises for a bad item: it becomes a "fail" record."""
    configure_threads(job.threads)
    started, t0 = time.time(), time.perf_counter()
    ds, net, body, full, objective = _worker_state(job)
    setup = time.perf_counter() - t0
    rec = _Recorder()
    prints: dict[int, str] = {}
    host = socket.gethostname()
    good = []
    for i, stem, fp in zip(job.indices, job.stems, job.prints, strict=True):
        if not 0 <= i < len(ds) or ds.stems[i] != stem:
            rec.fail(stem, f"{ds.annotations_path}: item {stem!r} is not item {i} on {host}: "
                     "every node must see the same pool at the same path", 0.0, fp)  # fmt: skip
            continue
        prints[i] = fp
        try:
            check_item_inputs(ds, i)
            good.append(i)
        except ValueError as e:
            rec.fail(stem, e, 0.0, fingerprint=fp)
    good, batch = load_chunk(ds, good, rec, prints)
    if good:
        run = BatchRun(ds, rec, net, body, full, objective, job.cfg, "cpu", prints, False, Path(job.pool_dir))
        run.fit_isolated(good, batch)
    return ShardResult(rec.records, time.perf_counter() - t0, setup, started, os.getpid(), host)


# ----------------------------------------------------------------------------------------------
# Driver side
# ----------------------------------------------------------------------------------------------


@dataclass
class _Shard:
    items: list[tuple[int, str, str]]  # (pool index, stem, fingerprint)
    split: bool = False  # already a one-item piece of a shard whose worker kept dying


@dataclass
class _Stats:
    """Figures of a run (``fit_pool_ray(...)["ray"]``): items fitted and skipped, shards; init_s:
    ray.init; wall_s: first shard submitted to last committed; first_start_s: first submitted to
    the first task started (worker processes starting and importing); task_s / setup_s: the tasks'
    wall time and the part of it spent loading (sums over tasks); commit_s: the driver's commits;
    flushes: summary.json rewrites; split_shards, failed_shards; worker_pids: those that answered."""

    engine: str = "ray"
    address: str = "local"
    workers: int = 0
    threads_per_worker: int = 1
    items: int = 0
    skipped: int = 0
    shards: int = 0
    init_s: float = 0.0
    wall_s: float = 0.0
    task_s: float = 0.0
    setup_s: float = 0.0
    first_start_s: float = 0.0
    commit_s: float = 0.0
    flushes: int = 0
    split_shards: int = 0
    failed_shards: int = 0
    worker_pids: list[int] = field(default_factory=list)


def _pool_stamp(pool_dir: Path) -> str:
    st = (pool_dir / ANNOTATIONS).stat()
    return f"{st.st_size}:{st.st_mtime_ns}"


@contextmanager
def _ray_session(rc: RayConfig, stats: _Stats) -> Iterator[Any]:
    """The Ray module, initialised as ``rc`` says (and shut down after, if this call started it)."""
    ray = _import_ray()
    if ray.is_initialized():
        stats.address = "existing session"
        yield ray
        return
    t = rc.threads_per_worker
    env = {"OMP_NUM_THREADS": str(t), "MKL_NUM_THREADS": str(t), "EVERYBODY_THREADS": str(t),
           "OMP_WAIT_POLICY": "PASSIVE"}  # fmt: skip
    kw: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.ERROR, "runtime_env": {"env_vars": env}}
    if rc.address is None:
        n = rc.workers or max(1, available_cpus() // t)
        mb = rc.object_store_mb or max(256, 64 * n)
        # worker_niceness 0: Ray runs workers at nice 15 by default, which starves them beside any other
        # job on a shared machine (the single-process label runs at nice 0); a cluster keeps its own setting
        kw.update(address="local", num_cpus=n * t, include_dashboard=False, object_store_memory=mb * 2**20,
                  _system_config={"worker_niceness": 0})  # fmt: skip
    else:
        kw.update(address=rc.address)
        stats.address = rc.address
    t0 = time.perf_counter()
    try:
        ray.init(**kw)
    except Exception as e:  # noqa: BLE001 - Ray raises many kinds; all mean "no cluster"
        where = "a local Ray instance" if rc.address is None else f"the Ray cluster at {rc.address}"
        raise LabelEngineError(f"could not start {where}: {type(e).__name__}: {' '.join(str(e).split())[:300]}") from None
    stats.init_s = time.perf_counter() - t0
    try:
        yield ray
    finally:
        ray.shutdown()


def _concurrency(ray: Any, rc: RayConfig) -> int:
    if rc.workers is not None:
        return rc.workers
    cpus = float(ray.cluster_resources().get("CPU", 1))
    return max(1, int(cpus // rc.threads_per_worker))


def _error_line(e: BaseException) -> str:
    """One line for a Ray error: the task's own exception when there is one."""
    ray = _import_ray()
    if isinstance(e, ray.exceptions.RayTaskError) and getattr(e, "cause", None) is not None:
        c = e.cause
        return " ".join(f"{type(c).__name__}: {c}".split())[:500]
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return f"{type(e).__name__}: {lines[0] if lines else ''}"[:500]


def fit_pool_ray(
    pool_dir: str | Path,
    out_dir: str | Path,
    cfg: Any = None,
    ray_cfg: RayConfig | None = None,
    *,
    regressor: Any = None,
    batch_size: int = 32,
    device: str = "cpu",
    progress: bool = True,
    limit: int | None = None,
    retry_failed: bool = True,
) -> dict[str, Any]:
    """Fit every item of ``pool_dir`` on Ray into ``out_dir/fits``; returns the summary dict of
    ``fit_dataset`` plus ``"ray"``: the run's figures (workers, shards, init_s, wall_s, task_s, ...).

    ``limit``: the first ``limit`` items only. Raises MissingRay without Ray, LabelEngineError when
    Ray cannot start or its cluster dies, DataError / ValueError as ``fit_dataset`` does."""
    cfg = cfg or FitConfig()
    validate_config(cfg)
    rc = ray_cfg or RayConfig()
    rc.validate()
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size {batch_size!r}: expected an integer >= 1")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise ValueError(f"limit {limit!r}: expected an integer >= 1 (or None for every item)")
    if device != "cpu":
        raise ValueError(f"device {device!r}: the Ray engine fits on CPUs (label in one process for a GPU)")
    _import_ray()
    pool = Path(pool_dir).resolve()
    ds = Dataset(pool)
    net = (regressor or reg.load_default()).to("cpu").eval()
    settings = asdict(cfg)
    limits = settings.pop("plausibility")  # the same settings and hash as fit_dataset: either resumes the other
    settings_hash = json_hash({"settings": settings, "plausibility": limits, "regressor": regressor_hash(net)})
    stats = _Stats(threads_per_worker=rc.threads_per_worker)
    writer = FitWriter(out_dir, method=cfg.method, settings=settings, flush_every=2**62, dataset=str(pool))
    try:
        n = len(ds) if limit is None else min(limit, len(ds))
        shards = []
        for start in range(0, n, batch_size):  # a fixed grid: a resumed shard holds the items it held before
            cell = []
            for i in range(start, min(start + batch_size, n)):
                fp = item_fingerprint(ds, i, settings_hash)
                old = writer.entry(ds.stems[i])
                if old is not None and old.get("fingerprint") == fp and (old["status"] != "failed" or not retry_failed):
                    stats.skipped += 1
                    continue
                cell.append((i, ds.stems[i], fp))
            if cell:
                shards.append(_Shard(cell))
        stats.items, stats.shards = sum(len(sh.items) for sh in shards), len(shards)
        if shards:
            with _ray_session(rc, stats) as ray:
                _run_shards(ray, shards, writer, net, cfg, settings_hash, pool, rc, stats, progress)
    finally:
        writer.close()
    out = writer.to_json()
    out["ray"] = asdict(stats)
    return out


def _run_shards(ray: Any, shards: list[_Shard], writer: Any, net: Any, cfg: Any, settings_hash: str, pool: Path,
                rc: RayConfig, stats: _Stats, progress: bool) -> None:  # fmt: skip
    """Submit the shards (a bounded queue), commit each result as it arrives, one progress bar."""

    crash = (ray.exceptions.WorkerCrashedError, ray.exceptions.OutOfMemoryError, ray.exceptions.NodeDiedError,
             ray.exceptions.ObjectLostError)  # fmt: skip
    fatal = (ray.exceptions.LocalRayletDiedError, ray.exceptions.RaySystemError)
    n_workers = _concurrency(ray, rc)
    stats.workers = n_workers
    task = ray.remote(fit_shard).options(num_cpus=rc.threads_per_worker, max_retries=rc.max_retries,
                                         retry_exceptions=False)  # fmt: skip
    net_ref = ray.put(net)
    stamp = _pool_stamp(pool)
    total = sum(len(s.items) for s in shards)
    bar = tqdm(total=total, desc=f"label {cfg.method} on Ray ({n_workers} worker{'s' if n_workers != 1 else ''})", unit="img", disable=not progress,
               dynamic_ncols=True)  # fmt: skip
    queue, pending = deque(shards), {}
    limit = n_workers * rc.queue_per_worker
    pids: set[int] = set()
    failed = 0
    last_flush, flush_cost = time.perf_counter(), 0.0
    t0, epoch0 = time.perf_counter(), time.time()
    first = None
    try:
        while queue or pending:
            while queue and len(pending) < limit:
                sh = queue.popleft()
                job = ShardJob(str(pool), stamp, [i for i, _, _ in sh.items], [s for _, s, _ in sh.items],
                               [f for _, _, f in sh.items], cfg, settings_hash, rc.threads_per_worker, [net_ref])  # fmt: skip
                pending[task.remote(job)] = sh
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                sh = pending.pop(ref)
                tc = time.perf_counter()
                try:
                    res = ray.get(ref)
                except fatal as e:
                    raise LabelEngineError(f"the Ray cluster failed: {_error_line(e)}; rerun to resume") from None
                except crash as e:
                    if len(sh.items) > 1 and not sh.split:  # find the item that kills its worker: one by one
                        stats.split_shards += 1
                        queue.extendleft(reversed([_Shard([it], split=True) for it in sh.items]))
                        continue
                    stats.failed_shards += 1
                    failed += _fail_all(writer, sh, f"worker died {rc.max_retries + 1} times: {_error_line(e)}")
                except ray.exceptions.RayError as e:
                    stats.failed_shards += 1
                    failed += _fail_all(writer, sh, f"shard failed on Ray: {_error_line(e)}")
                else:
                    pids.add(res.pid)
                    first = res.started if first is None else min(first, res.started)
                    stats.task_s += res.seconds
                    stats.setup_s += res.setup_s
                    failed += _commit(writer, sh, res)
                bar.update(len(sh.items))
                bar.set_postfix(failed=failed, refresh=False)
                now = time.perf_counter()
                stats.commit_s += now - tc
                if now - last_flush >= max(rc.flush_interval_s, 10 * flush_cost):
                    writer.flush()
                    last_flush = time.perf_counter()
                    flush_cost = last_flush - now
                    stats.flushes += 1
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        bar.close()
        stats.wall_s = time.perf_counter() - t0
        stats.first_start_s = max(0.0, first - epoch0) if first is not None else 0.0
        stats.worker_pids = sorted(pids)


def _fail_all(writer: Any, sh: _Shard, msg: str) -> int:
    for _, stem, fp in sh.items:
        writer.fail(stem, msg, 0.0, fingerprint=fp)
    return len(sh.items)


def _commit(writer: Any, sh: _Shard, res: ShardResult) -> int:
    """Replay a shard's records on the FitWriter (npz atomically, then the entry); returns the
    number of items that ended "failed". Records of stems outside the shard are ignored."""
    prints = {stem: fp for _, stem, fp in sh.items}
    final: dict[str, str] = {}
    for kind, stem, kw in res.records:
        if stem not in prints:
            continue
        if kind == "write":
            try:
                writer.write(stem, **kw)
                final[stem] = "ok"
            except (DataError, ValueError, TypeError, OSError) as e:
                writer.fail(stem, e, float(kw.get("seconds") or 0.0), fingerprint=prints[stem])
                final[stem] = "failed"
        elif kind == "fail":
            writer.fail(stem, kw["error"], kw["seconds"], fingerprint=kw.get("fingerprint") or prints[stem])
            final[stem] = "failed"
        elif kind == "note":
            writer.note(stem, **kw)
    for stem, fp in prints.items():
        if stem not in final:
            writer.fail(stem, "no result for this item came back from its worker", 0.0, fingerprint=fp)
            final[stem] = "failed"
    return sum(v == "failed" for v in final.values())
