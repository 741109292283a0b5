"""Dask clusters for the studies, calibration and fleet replay: local by default, remote on request.

Every command that spreads work (``sweep``, ``report``, ``calibrate``, ``replay`` of many bags)
takes the same options (:func:`add_cluster_options`) and connects through :func:`dask_client`:

* no scheduler: a local cluster, one worker per core (the kernel is serial, so a worker per
  core is what scales): single-threaded worker processes, or, for the steady-state points
  of sweeps and reports (``threads=True``), threads of one worker in this process: their
  time is in the compiled kernel, which releases the GIL, and threads save each process's
  start, imports and kernel loading (a README sweep 1.14-1.37 times as fast, the same table);
* ``tcp://host:8786``: a scheduler on a trusted network;
* ``tls://host:8786``: a scheduler that demands TLS with client certificates. The
  certificates come from :class:`ClusterOptions` (``--tls-ca-file``, ``--tls-cert``,
  ``--tls-key``) or, when those are not given, from Dask's own configuration
  (``distributed.comm.tls.ca-file``, ``...tls.client.cert``, ``...tls.client.key`` in a YAML
  under ``~/.config/dask/`` or the file named by ``DASK_CONFIG``). Encryption is then
  required: a client without a certificate the scheduler's CA signed is refused.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from .arguments import number, scheduler_address
from .errors import UserError


class ClusterError(UserError):
    """The scheduler could not be reached or refused us; the message says which and why."""


@dataclass(frozen=True)
class ClusterOptions:
    scheduler: str | None = None   # address (tcp:// or tls://); None: a local cluster
    workers: int | None = None     # local workers (default: one per core)
    tls_ca_file: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    timeout: float = 20.0          # s to reach the scheduler

    def security(self):
        """Dask Security for a tls:// scheduler (None for tcp:// and local clusters)."""
        if not (self.scheduler or "").startswith("tls://"):
            return None
        from distributed.security import Security

        if self.tls_cert or self.tls_ca_file or self.tls_key:
            for name in ("tls_ca_file", "tls_cert", "tls_key"):
                path = getattr(self, name)
                if path is None or not Path(path).is_file():
                    given = "not given" if path is None else f"{path}: no such file"
                    raise ClusterError(f"--{name.replace('_', '-')} {given}: a tls:// scheduler needs the CA file, "
                                       "the client certificate and its key (--tls-ca-file, --tls-cert, --tls-key), "
                                       "each an existing file")
            return Security(tls_ca_file=str(self.tls_ca_file), tls_client_cert=str(self.tls_cert),
                            tls_client_key=str(self.tls_key), require_encryption=True)
        security = Security()  # from Dask's configuration
        if not security.tls_ca_file:
            raise ClusterError(f"scheduler {self.scheduler}: tls:// needs certificates: --tls-ca-file, --tls-cert and "
                               "--tls-key, or distributed.comm.tls.* in Dask's configuration")
        return security


def _quiet_dask() -> None:
    """Keep Dask's own log lines off the user's terminal; the command reports what matters.

    A worker slow to stop on a busy machine ("Worker process still alive after 4.0 seconds,
    killing"), a task's "Compute Failed" with its traceback (the client raises the task's own
    refusal in one line), a closing nanny: all are expected events. Errors still show. Worker
    processes read the level from the environment when they import distributed."""
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")
    logging.getLogger("distributed").setLevel(logging.ERROR)


def add_cluster_options(parser) -> None:
    """Where the work runs, as options of a command: local cores, or a tcp:// / tls:// scheduler."""
    parser.add_argument("--scheduler", type=scheduler_address, default=None,
                        help="Dask scheduler, tcp://host:8786 or tls://host:8786 (default: local workers)")
    parser.add_argument("--workers", type=number(1, 256, integer=True), default=None,
                        help="local workers (default: one per core)")
    parser.add_argument("--tls-ca-file", type=Path, default=None,
                        help="tls://: the CA that signed the scheduler's certificate")
    parser.add_argument("--tls-cert", type=Path, default=None, help="tls://: this client's certificate (PEM)")
    parser.add_argument("--tls-key", type=Path, default=None, help="tls://: this client's private key (PEM)")


def cluster_options(args) -> ClusterOptions:
    """The :class:`ClusterOptions` of parsed :func:`add_cluster_options`; certificates without a
    tls:// scheduler, where they would mean nothing, refused."""
    for name in ("tls_ca_file", "tls_cert", "tls_key"):
        if getattr(args, name) is not None and not (args.scheduler or "").startswith("tls://"):
            raise ClusterError(f"--{name.replace('_', '-')} {getattr(args, name)}: a certificate for a tls:// "
                               f"scheduler; allowed only with --scheduler tls://HOST:PORT (got "
                               f"{args.scheduler or 'no --scheduler: a local cluster'})")
    return ClusterOptions(scheduler=args.scheduler, workers=args.workers, tls_ca_file=args.tls_ca_file,
                          tls_cert=args.tls_cert, tls_key=args.tls_key)


def _connect(options: ClusterOptions):
    """A Client of the scheduler at ``options.scheduler``, connected within ``options.timeout``.

    Dask bounds the TCP connect but not the handshake after it: something that accepts the
    connection and is no scheduler (an HTTP server) would hold the client for ever. So the
    client connects on a thread of its own, and a connection with no handshake by the timeout
    (and a little) is refused here; the thread, a daemon, is left to the process's end."""
    import dask
    from distributed import Client

    security = options.security()  # its refusals first, in this thread
    result = {}

    def connect():
        try:
            with dask.config.set({"distributed.comm.timeouts.connect": f"{options.timeout}s"}):
                result["client"] = Client(options.scheduler, security=security, timeout=options.timeout)
        except Exception as exc:
            result["error"] = exc

    thread = threading.Thread(target=connect, name="scheduler_connect", daemon=True)
    thread.start()
    thread.join(options.timeout + 5.0)
    if thread.is_alive():
        raise ClusterError(f"scheduler {options.scheduler}: no Dask handshake within {options.timeout + 5.0:g} s "
                           "(something answers there, but not a Dask scheduler): allowed the address of a running "
                           "dask scheduler")
    error = result.get("error")
    if isinstance(error, (OSError, TimeoutError)):
        raise ClusterError(f"scheduler {options.scheduler}: cannot connect ({error})") from None
    if error is not None:  # an answer that is no Dask message ("Unable to allocate 3.07 EiB")
        raise ClusterError(f"scheduler {options.scheduler}: the answer is not a Dask scheduler's "
                           f"({type(error).__name__}): allowed the address of a running dask scheduler") from None
    return result["client"]


@contextmanager
def dask_client(options: ClusterOptions | None = None, threads: bool = False):
    """A connected ``distributed.Client`` for the duration of the block; a local cluster is
    started and stopped with it: worker processes, or with ``threads`` one worker in this
    process with a thread per worker asked for (work that runs in nogil compiled code)."""
    _quiet_dask()
    from distributed import Client, LocalCluster

    options = options or ClusterOptions()
    cluster = None
    if options.scheduler:
        client = _connect(options)
    else:
        # The worker processes start with Ctrl-C ignored (an ignored signal stays ignored in
        # a child): a terminal's Ctrl-C reaches the whole process group, and each worker would
        # die printing its own traceback; this process alone takes it and closes the cluster.
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            n = options.workers or os.cpu_count() or 1
            cluster = LocalCluster(n_workers=1 if threads else n, threads_per_worker=n if threads else 1,
                                   processes=not threads, dashboard_address=None,
                                   # no dashboard; the scheduler's health/metrics server on a free
                                   # loopback port (default :8787 warns when another cluster has it)
                                   scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
        finally:
            if main:
                signal.signal(signal.SIGINT, previous)
        client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
