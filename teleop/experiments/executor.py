"""Where the work units of a study run: processes on this machine, or a Dask distributed cluster.

``palpate experiment`` and ``palpate compare-observers`` cut their work into
units (one palpation; one observer's tuning scan on one trial; ...), each a
module-level function of picklable arguments whose result depends only on
those arguments (every random draw comes from a seed inside them).  A study
maps such a function over its units with :meth:`StudyExecutor.map`, which
returns the results in the order of the units, like the builtin ``map``.  So
the results are the same, bit for bit, whichever executor computes them
(tests/test_executor.py), provided every machine runs the same code and the
same numerical libraries.

``--executor`` spellings (:func:`parse_executor`):

``local`` (default)
    this machine: ``jobs`` worker processes
    (:class:`concurrent.futures.ProcessPoolExecutor`), or the calling process
    itself when ``jobs`` is 1.
``dask://HOST:PORT``
    the Dask scheduler listening at ``tcp://HOST:PORT``, through
    :meth:`distributed.Client.get_executor` (a concurrent.futures-style
    executor).  The scheduler spreads the units over its workers; ``jobs`` does
    not apply.  Needs the ``cluster`` extra (``pip install 'palpate[cluster]'``)
    here and on every worker (docs/experiment.md, "On a Dask cluster").
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass

from device.errors import ConfigError

LOCAL = "local"
DASK_SCHEME = "dask://"
EXECUTOR_HELP = ("where the work runs: 'local' (this machine's processes, see --jobs; default) or 'dask://HOST:PORT' "
                 "(a Dask distributed scheduler; every worker needs palpate installed with its 'cluster' extra)")
#: how long to wait for the scheduler to answer, and then for its first worker, s
CONNECT_TIMEOUT = 30.0
#: packages whose versions must agree between this process and the workers for bit-identical results
_CHECKED_PACKAGES = ("palpate", "numpy", "scipy", "numba", "pin", "filterpy")


def parse_executor(spec: str) -> str | None:
    """The scheduler address ``tcp://HOST:PORT`` for ``dask://HOST:PORT``; None for ``local``.

    Raises
    ------
    ConfigError
        For any other spelling (the message names the input and what is accepted).
    """
    if spec == LOCAL:
        return None
    if isinstance(spec, str) and spec.startswith(DASK_SCHEME):
        host, sep, port = spec[len(DASK_SCHEME):].rpartition(":")
        if sep and host and "/" not in host and port.isdigit() and 0 < int(port) < 65536:
            return f"tcp://{host}:{int(port)}"
    raise ConfigError(f"--executor {spec!r}: expected 'local' or 'dask://HOST:PORT' (the Dask scheduler's host and "
                      "port, e.g. dask://127.0.0.1:8786)")


@dataclass
class StudyExecutor:
    """What a study maps its work units with.

    Attributes
    ----------
    description : str
        For reports, e.g. ``local, 2 processes`` or ``dask://host:8786, 8 workers``.
    workers : int
        Units that can run at once (processes here, or the cluster's workers when it was opened).
    """

    description: str
    workers: int
    _executor: Executor | None = None

    def map(self, fn: Callable, iterable: Iterable, chunksize: int = 1) -> Iterator:
        """``fn`` over ``iterable``, results in input order (``chunksize`` applies to local processes only)."""
        if self._executor is None:
            return map(fn, iterable)
        return self._executor.map(fn, iterable, chunksize=chunksize)


@contextmanager
def open_executor(spec: str = LOCAL, jobs: int | None = None) -> Iterator[StudyExecutor]:
    """A :class:`StudyExecutor` for ``spec`` (module docstring); its processes or client are closed on exit.

    Parameters
    ----------
    spec : str
        ``local`` or ``dask://HOST:PORT``.
    jobs : int, optional
        Local worker processes (default: all cores); 1 runs the units in this process.
    """
    address = parse_executor(spec)
    if address is None:
        jobs = jobs or os.cpu_count() or 1
        if not (isinstance(jobs, int) and jobs >= 1):
            raise ConfigError(f"--jobs {jobs!r}: expected a positive number of processes")
        if jobs == 1:
            yield StudyExecutor("local, 1 process", 1)
            return
        pool = ProcessPoolExecutor(jobs)
        try:
            yield StudyExecutor(f"local, {jobs} processes", jobs, pool)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)   # Ctrl-C: drop the queued units instead of running them
        return
    client = _connect(spec, address)
    try:
        workers = len(client.nthreads())
        yield StudyExecutor(f"{spec}, {workers} worker(s)", workers, client.get_executor(pure=False))
    finally:
        client.close()


def _connect(spec: str, address: str):
    """A Dask client of the scheduler at ``address`` with at least one worker that has palpate installed."""
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError(f"--executor {spec}: Dask distributed is not installed; pip install 'palpate[cluster]'") from None
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT, set_as_default=False)
    except OSError as exc:   # refused, unreachable, timed out
        raise ConnectionError(f"--executor {spec}: no Dask scheduler answered at {address} within "
                              f"{CONNECT_TIMEOUT:g} s ({exc})") from None
    try:
        try:
            client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
        except TimeoutError:
            raise ConnectionError(f"--executor {spec}: the scheduler has no worker after {CONNECT_TIMEOUT:g} s; "
                                  f"start some with 'dask worker {address} --nthreads 1'") from None
        _check_versions(spec, client)
    except BaseException:
        client.close()
        raise
    return client


def _check_versions(spec: str, client) -> None:
    """palpate must be importable on every worker (else: ConfigError); other version differences warn."""
    from importlib.metadata import PackageNotFoundError, version

    for name in _CHECKED_PACKAGES:
        try:
            mine = version(name)
        except PackageNotFoundError:
            mine = None
        theirs = client.run(version, name, on_error="return")   # importlib's own function: no palpate needed there
        for worker, v in sorted(theirs.items()):
            if isinstance(v, BaseException):
                if name == "palpate":
                    raise ConfigError(f"--executor {spec}: worker {worker} has no palpate installed; install the same "
                                      "palpate (pip install 'palpate[cluster]') on every worker")
                v = None
            if v != mine:
                warnings.warn(f"--executor {spec}: worker {worker} has {name} {v}, this process {mine}; results may "
                              "differ in the last digits from a local run", RuntimeWarning, stacklevel=4)
