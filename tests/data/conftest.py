"""A real PostgreSQL server for the SQL import tests, started on loopback in a temporary folder."""

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

import pytest

INSTALL_HINT = ("Debian's `postgresql` package; `make test` installs it with apt-get where it can "
                "(`make system-deps`)")


def _bindir() -> Path | None:
    found = glob.glob("/usr/lib/postgresql/*/bin/initdb")
    if found:
        newest = max(found, key=lambda p: int(Path(p).parts[-3]) if Path(p).parts[-3].isdigit() else 0)
        return Path(newest).parent
    which = shutil.which("initdb")
    return Path(which).resolve().parent if which else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def postgres_url():
    """postgresql://tether@127.0.0.1:PORT/postgres of a throwaway server, stopped at the end.

    initdb and postgres refuse to run as root, so as root the server runs as the `postgres`
    system user that the Debian package creates.
    """
    bindir = _bindir()
    if bindir is None:
        pytest.skip(f"PostgreSQL NOT TESTED: no initdb found ({INSTALL_HINT})")
    user = None
    if os.geteuid() == 0:
        try:
            pw = pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("PostgreSQL NOT TESTED: running as root and there is no `postgres` system "
                        f"user to run the server as ({INSTALL_HINT})")
        user = "postgres"
    base = Path(tempfile.mkdtemp(prefix="tether-pg-"))
    if user is not None:
        os.chown(base, pw.pw_uid, pw.pw_gid)
    data, port = base / "data", _free_port()

    def run(*args):
        ids = {} if user is None else {"user": user, "group": pw.pw_gid, "extra_groups": []}
        return subprocess.run([str(a) for a in args], cwd=base, capture_output=True, text=True,
                              timeout=120, **ids)

    started = False
    try:
        init = run(bindir / "initdb", "-D", data, "-U", "tether", "--auth=trust", "--no-sync",
                   "-E", "UTF8", "--locale=C")
        assert init.returncode == 0, f"initdb failed: {init.stderr}"
        start = run(bindir / "pg_ctl", "-D", data, "-l", base / "server.log", "-w", "-t", "60",
                    "-o", f"-p {port} -k {base} -c listen_addresses=127.0.0.1 -c fsync=off", "start")
        log = (base / "server.log").read_text() if (base / "server.log").exists() else ""
        assert start.returncode == 0, f"pg_ctl start failed: {start.stderr}\n{log}"
        started = True
        yield f"postgresql://tether@127.0.0.1:{port}/postgres"
    finally:
        if started:
            run(bindir / "pg_ctl", "-D", data, "-m", "immediate", "-w", "stop")
        shutil.rmtree(base, ignore_errors=True)
