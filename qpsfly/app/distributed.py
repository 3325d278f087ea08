"""The Dask runner of ``qpsfly montecarlo`` and ``qpsfly batch``: cluster, chunks, Parquet.

* :func:`dask_client` -- a LocalCluster of ``workers`` processes with one thread each
  (the kernels are numba, single-threaded), or an existing cluster's scheduler
  (``tcp://HOST:PORT``) that must answer within ``connect_timeout_s``. The same code runs
  on both.
* :func:`run_chunks` -- the shared input (a Monte Carlo setup, a batch's mission and map)
  is scattered once to every worker, the items go out as coarse tasks of ``chunk`` items
  each, and every finished task's rows are handed back as it completes. Workers need the
  installed package only: the map and the plan travel with the shared input, never as a
  path.
* :class:`ChunkStore` -- each finished task's rows are one Parquet file under
  ``DIR/runs/<key>/`` (written atomically), so a run that stops part-way keeps what it
  finished and a rerun with the same key skips it. The key names the mission hash, the
  seed and the package version (:attr:`qpsfly.app.montecarlo.MonteCarloSetup.key`).

Imports Dask and pyarrow (the ``scale`` extra) at the top: the CLI loads this module
inside its handlers only.
"""

from __future__ import annotations

import logging
import math
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

try:
    import pyarrow as pa
    import pyarrow.parquet as pq
    from distributed import Client, LocalCluster, as_completed
except ImportError as _exc:  # pragma: no cover - the scale extra is missing
    from qpsfly.errors import QpsflyError

    raise QpsflyError(f"qpsfly montecarlo / batch need the scale extra "
                      f"(pip install 'qpsfly[scale]'): {_exc}") from None

from qpsfly.app import montecarlo as mc
from qpsfly.errors import QpsflyError
from qpsfly.fileio import atomic_output

__all__ = [
    "ChunkStore",
    "ClusterError",
    "MonteCarloResult",
    "arrow_schema",
    "chunk_size_for",
    "dask_client",
    "run_chunks",
    "run_montecarlo",
    "write_table",
]

#: Most items in one task (a Monte Carlo run of a short mission takes ~0.05-0.5 s).
MAX_CHUNK = 50
#: Tasks per worker aimed at. The workers idle at the end for about half a task each, a
#: share of about 1 / (2 x this) of the wall time (12.5 % at 4, measured 11.6 %); a task's
#: own scheduling costs a few ms, so 12 keeps both small.
TASKS_PER_WORKER = 12

_ARROW_TYPES = {"int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_(),
                "string": pa.string()}


class ClusterError(QpsflyError):
    """The Dask cluster cannot be reached or lost its workers."""


def arrow_schema(columns: Sequence[tuple[str, str]]) -> pa.Schema:
    """A pyarrow schema from (name, type) pairs (int64 | float64 | bool | string)."""
    return pa.schema([pa.field(name, _ARROW_TYPES[kind]) for name, kind in columns])


@contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None, *,
                connect_timeout_s: float = 5.0) -> Iterator[Client]:
    """A Dask client: of a new LocalCluster, or of the scheduler at ``scheduler``.

    Parameters
    ----------
    workers : int, optional
        LocalCluster worker processes (default 2), one thread each.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running scheduler (instead of a LocalCluster).
    connect_timeout_s : float
        How long a scheduler may take to answer, s.

    Raises
    ------
    ClusterError
        The scheduler does not answer in time, its address is malformed, no worker joins
        it within the timeout, or a worker runs another qpsfly version.
    """
    cluster = None
    if scheduler is not None:
        if "://" not in scheduler:
            raise ClusterError(f"--scheduler {scheduler!r}: expected tcp://HOST:PORT")
        try:
            client = Client(scheduler, timeout=connect_timeout_s, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            if isinstance(exc, (OSError, TimeoutError)):
                why = f"no answer within {connect_timeout_s:g} s"
            raise ClusterError(f"scheduler {scheduler}: {why}") from None
    else:
        n = 2 if workers is None else int(workers)
        if n < 1:
            raise ClusterError(f"--workers must be >= 1, got {n}")
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster, set_as_default=False)
    try:
        if cluster is None:
            _check_workers(client, scheduler, connect_timeout_s)
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _qpsfly_version() -> str:
    from qpsfly import __version__

    return __version__


def _check_workers(client: Client, scheduler: str, timeout_s: float) -> None:
    """A running cluster must have a worker, and every worker this qpsfly version."""
    from qpsfly import __version__

    try:
        client.wait_for_workers(1, timeout=timeout_s)
    except (OSError, TimeoutError):
        raise ClusterError(f"scheduler {scheduler}: no worker joined within "
                           f"{timeout_s:g} s") from None
    try:
        versions = client.run(_qpsfly_version)
    except Exception as exc:  # noqa: BLE001 - a worker without qpsfly cannot unpickle it
        why = str(exc).splitlines()[0] if str(exc) else ""
        raise ClusterError(f"scheduler {scheduler}: a worker cannot run qpsfly "
                           f"({type(exc).__name__}: {why})") from None
    other = {w: v for w, v in versions.items() if v != __version__}
    if other:
        worker, version = next(iter(other.items()))
        raise ClusterError(f"scheduler {scheduler}: worker {worker} has qpsfly {version}, "
                           f"this is {__version__} (install the same version on every worker)")


def chunk_size_for(n_items: int, n_workers: int, chunk: int | None = None) -> int:
    """Items per task: ``chunk``, else about TASKS_PER_WORKER tasks per worker (at most
    MAX_CHUNK items each)."""
    if chunk is not None:
        if int(chunk) < 1:
            raise ClusterError(f"chunk size must be >= 1, got {chunk}")
        return int(chunk)
    per = math.ceil(max(n_items, 1) / (TASKS_PER_WORKER * max(n_workers, 1)))
    return max(1, min(MAX_CHUNK, per))


def run_chunks(client: Client, func: Callable[[Any, list], list], shared: Any,
               items: Sequence, chunk: int, on_rows: Callable[[list], None]) -> None:
    """Run ``func(shared, items[k:k + chunk])`` on the cluster for every chunk.

    ``shared`` is scattered to every worker once; ``on_rows`` gets each task's rows as it
    completes (in completion order). A task's exception is raised here after the chunks
    finished before it were handed over.
    """
    if not items:
        return
    shared_future = client.scatter(shared, broadcast=True, hash=False)
    chunks = [list(items[k:k + chunk]) for k in range(0, len(items), chunk)]
    futures = [client.submit(func, shared_future, c, pure=False) for c in chunks]
    try:
        for future in as_completed(futures, loop=client.loop):
            try:
                rows = future.result()
            except QpsflyError:
                raise
            except Exception as exc:  # KilledWorker, CommClosedError, ...
                if type(exc).__module__.startswith("distributed"):
                    raise ClusterError(f"the cluster lost a task ({type(exc).__name__}: "
                                       f"{str(exc).splitlines()[0] if str(exc) else ''})"
                                       ) from None
                raise
            on_rows(rows)
    finally:
        for f in futures:
            f.cancel()


def write_table(path: Path, rows: Sequence[dict], schema: pa.Schema) -> Path:
    """Write ``rows`` (column name -> value) as one Parquet file, atomically."""
    table = pa.Table.from_pylist(list(rows), schema=schema)
    with atomic_output(path, QpsflyError, "Parquet file") as tmp:
        pq.write_table(table, tmp)
    return path


class ChunkStore:
    """Finished rows of one key, a Parquet file per finished task.

    Parameters
    ----------
    root : Path
        The ``runs`` folder of the output directory.
    key : str
        What the rows are filed under (``<mission hash>-seed<S>-v<version>``).
    columns : sequence of (name, type)
    index_column : str
        The column identifying a row (``seed_index``).
    """

    def __init__(self, root: Path, key: str, columns: Sequence[tuple[str, str]],
                 index_column: str = "seed_index") -> None:
        self.dir = Path(root) / key
        self.schema = arrow_schema(columns)
        self.index_column = index_column

    def _files(self) -> list[Path]:
        return sorted(self.dir.glob("chunk-*.parquet")) if self.dir.is_dir() else []

    def _read(self, path: Path, columns: list[str] | None = None) -> pa.Table:
        try:
            stored = pq.read_schema(path).names
            missing = [n for n in (columns or self.schema.names) if n not in stored]
            if missing:
                raise ValueError(f"no column {missing[0]}: stored by another qpsfly")
            return pq.read_table(path, columns=columns, schema=self.schema)
        except (pa.ArrowException, OSError, ValueError) as exc:
            why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise QpsflyError(f"{path}: unreadable stored rows ({why}); remove the file to "
                              "run them again") from None

    def finished(self) -> set[int]:
        """Indices with a stored row."""
        out: set[int] = set()
        for f in self._files():
            out.update(self._read(f, [self.index_column]).column(0).to_pylist())
        return out

    def write(self, rows: Sequence[dict]) -> Path | None:
        """Store one task's rows (nothing for none)."""
        if not rows:
            return None
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise QpsflyError(f"{self.dir}: cannot create ({exc.strerror or exc})") from None
        idx = sorted(int(r[self.index_column]) for r in rows)
        name = f"chunk-{idx[0]:07d}-{idx[-1]:07d}-{uuid.uuid4().hex[:8]}.parquet"
        return write_table(self.dir / name, rows, self.schema)

    def read(self, indices: Sequence[int] | None = None) -> list[dict]:
        """The stored rows (one per index, the first stored), sorted by index."""
        files = self._files()
        if not files:
            return []
        table = pa.concat_tables([self._read(f) for f in files])
        seen: dict[int, dict] = {}
        for row in table.to_pylist():
            seen.setdefault(int(row[self.index_column]), row)
        keep = seen.keys() if indices is None else [i for i in indices if i in seen]
        return [seen[i] for i in sorted(keep)]


@dataclass(frozen=True)
class MonteCarloResult:
    """What :func:`run_montecarlo` did.

    Attributes
    ----------
    rows : list of dict
        One per run 0..N-1 (:data:`qpsfly.app.montecarlo.COLUMNS`), by seed index.
    flown, skipped : int
        Runs flown now, and runs found finished under the same key.
    wall_s : float
        Wall time of the flying (cluster start-up included), s.
    tasks : int
        Tasks submitted.
    table : Path
        ``DIR/montecarlo.parquet``.
    """

    rows: list
    flown: int
    skipped: int
    wall_s: float
    tasks: int
    table: Path


def run_montecarlo(setup: mc.MonteCarloSetup, runs: int, out_dir: Path, *,
                   workers: int | None = None, scheduler: str | None = None,
                   chunk: int | None = None, connect_timeout_s: float = 5.0,
                   progress: Callable[[str, float], None] | None = None) -> MonteCarloResult:
    """Fly runs 0..runs-1 of ``setup`` that ``out_dir`` does not hold yet; all N rows.

    Finished tasks are stored as they complete (:class:`ChunkStore`); the N rows are then
    written to ``out_dir/montecarlo.parquet``.
    """
    runs = int(runs)
    if runs < 1:
        raise mc.MonteCarloError(f"--runs must be >= 1, got {runs}")
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise QpsflyError(f"{out_dir}: cannot create ({exc.strerror or exc})") from None
    store = ChunkStore(out_dir / "runs", setup.key, mc.COLUMNS)
    done = store.finished() & set(range(runs))
    todo = [i for i in range(runs) if i not in done]
    report = progress or (lambda stage, fraction: None)
    t0 = time.perf_counter()
    tasks = 0
    if todo:
        count = [len(done)]
        report(f"montecarlo {count[0]}/{runs} runs ({len(done)} finished before)",
               count[0] / runs)

        def on_rows(rows: list) -> None:
            store.write(rows)
            count[0] += len(rows)
            report(f"montecarlo {count[0]}/{runs} runs", count[0] / runs)

        with dask_client(workers, scheduler, connect_timeout_s=connect_timeout_s) as client:
            n_workers = max(1, len(client.nthreads()))
            size = chunk_size_for(len(todo), n_workers, chunk)
            tasks = math.ceil(len(todo) / size)
            run_chunks(client, mc.fly_chunk, setup, todo, size, on_rows)
    wall = time.perf_counter() - t0
    rows = store.read(range(runs))
    missing = runs - len(rows)
    if missing:
        raise QpsflyError(f"{missing} runs have no stored result in {store.dir}")
    table = write_table(out_dir / "montecarlo.parquet", rows, store.schema)
    return MonteCarloResult(rows, len(todo), len(done), wall, tasks, table)
