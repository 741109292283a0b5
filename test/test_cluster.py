"""Scale-out that is safe on a shared network: a sweep on a TLS scheduler, and a client without
certificates refused (real `dask scheduler` and `dask worker` processes, certificates made
with openssl for the test)."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from rosgraph import ROOT

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make certificates")


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _certificates(folder: Path, name: str) -> dict:
    """A CA, and a certificate with its key signed by it (for 127.0.0.1)."""
    folder.mkdir(parents=True)
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", f"/CN={name} test CA",
             "-keyout", "ca.key", "-out", "ca.pem", cwd=folder)
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=127.0.0.1", "-keyout", "node.key",
             "-out", "node.csr", cwd=folder)
    (folder / "san.cnf").write_text("subjectAltName=IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", "node.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-days", "2", "-extfile", "san.cnf", "-out", "node.pem", cwd=folder)
    return {"ca": folder / "ca.pem", "cert": folder / "node.pem", "key": folder / "node.key"}


def _tls_args(c: dict) -> list[str]:
    return ["--tls-ca-file", str(c["ca"]), "--tls-cert", str(c["cert"]), "--tls-key", str(c["key"])]


@pytest.fixture(scope="module")
def tls_scheduler(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tls")
    certs = _certificates(tmp / "ok", "project")
    dask = str(Path(sys.executable).with_name("dask"))
    env = dict(os.environ, DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION="True")
    sched_file = tmp / "scheduler.json"
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--protocol", "tls",
                               "--no-dashboard", "--scheduler-file", str(sched_file), *_tls_args(certs)],
                              env=env, stdout=subprocess.DEVNULL, stderr=open(tmp / "scheduler.log", "w"))]
    address, deadline = None, time.time() + 60
    while address is None and time.time() < deadline:
        time.sleep(0.2)
        try:
            address = json.loads(sched_file.read_text())["address"]
        except (OSError, ValueError, KeyError):  # not written yet, or half written
            pass
    assert address, (tmp / "scheduler.log").read_text()
    procs.append(subprocess.Popen([dask, "worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                                   *_tls_args(certs)], env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                                  stderr=open(tmp / "worker.log", "w")))
    yield dict(address=address, certs=certs, tmp=tmp)
    # the worker first, while its scheduler still answers its goodbye (terminated together,
    # the worker spends seconds retrying a scheduler that is gone), then the scheduler
    for p in reversed(procs):
        p.terminate()
        p.wait(timeout=30)


def _sweep(args, tmp: Path, timeout=240):
    return subprocess.run([sys.executable, "-m", "gear_vibration", "sweep", "speed", "--start", "1000", "--stop", "1000",
                           "--reliefs", "none", "--cache", str(tmp / "cache"), *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_sweep_runs_on_a_tls_scheduler_with_certificates_and_equals_the_local_run(tls_scheduler, tmp_path):
    remote = _sweep(["--scheduler", tls_scheduler["address"], *_tls_args(tls_scheduler["certs"]),
                     "-o", str(tmp_path / "remote.csv")], tmp_path / "r")
    assert remote.returncode == 0, remote.stderr[-2000:]
    local = _sweep(["--workers", "1", "-o", str(tmp_path / "local.csv")], tmp_path / "l")
    assert local.returncode == 0, local.stderr[-2000:]
    a, b = pd.read_csv(tmp_path / "remote.csv"), pd.read_csv(tmp_path / "local.csv")
    pd.testing.assert_frame_equal(a, b)  # the same kernel on the same point: the same numbers


@pytest.mark.slow
def test_a_client_without_the_projects_certificates_is_refused(tls_scheduler, tmp_path):
    address = tls_scheduler["address"]
    # no certificates at all: refused before connecting, one line naming what is missing
    none = _sweep(["--scheduler", address], tmp_path / "a", timeout=120)
    assert none.returncode == 2 and "tls:// needs certificates" in none.stderr and "Traceback" not in none.stderr
    # a certificate from another CA: the scheduler's handshake refuses it
    rogue = _certificates(tmp_path / "rogue", "rogue")
    other = _sweep(["--scheduler", address, *_tls_args(rogue)], tmp_path / "b", timeout=120)
    assert other.returncode == 2 and f"scheduler {address}: cannot connect" in other.stderr, other.stderr[-2000:]
    # and the plain protocol on the TLS port gets nowhere
    plain = _sweep(["--scheduler", address.replace("tls://", "tcp://")], tmp_path / "c", timeout=120)
    assert plain.returncode == 2 and "cannot connect" in plain.stderr, plain.stderr[-2000:]
