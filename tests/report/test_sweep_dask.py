"""`iapf sweep --scheduler`: on a real Dask scheduler and workers (processes on 127.0.0.1) and
on `local`, the same rows as in one process; one clear line for a bad address, a scheduler
nobody runs, a scheduler without workers, a worker whose runs raise, and no Dask installed."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.report.test_sweep import REPO, iapf, small_mission
from tests.support import TIMEOUT_SCALE, free_tcp_port

# 1 density x 2 seeds x 2 methods: four runs of about a second each
SWEEP = ("--density", "0.01", "--seeds", "2", "--no-plots")


class Processes:
    """Dask processes started for one test, each in its own session, all ended at exit."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.started: list[tuple[subprocess.Popen[bytes], Path]] = []

    def start(self, name: str, *args: str, env: dict[str, str] | None = None) -> None:
        log = self.folder / f"{name}.log"
        with log.open("wb") as fh:
            proc = subprocess.Popen(
                [sys.executable, "-m", *args],
                stdout=fh,
                stderr=subprocess.STDOUT,
                cwd=self.folder,
                env=env,
                start_new_session=True,  # the worker's nanny children die with it
            )
        self.started.append((proc, log))

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Poll ``predicate``; fail with the logs once a process ended or the time is up."""
        deadline = time.monotonic() + timeout_s * TIMEOUT_SCALE
        while not predicate():
            if any(proc.poll() is not None for proc, _ in self.started):
                raise AssertionError(f"a Dask process ended before {what}{self.logs()}")
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}{self.logs()}")
            time.sleep(0.05)

    def scheduler(self) -> str:
        """A scheduler on a free port of 127.0.0.1; its address."""
        info = self.folder / "scheduler.json"
        self.start("scheduler", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                   "--port", "0", "--no-dashboard", "--scheduler-file", str(info),
                   "--idle-timeout", "300s")  # fmt: skip
        self.wait_for(lambda: self._read(info) is not None, 30.0, "the scheduler's address")
        address = self._read(info)
        assert address is not None
        return address

    def workers(self, address: str, n: int, env: dict[str, str] | None = None) -> None:
        """``n`` single-threaded worker processes, registered with the scheduler."""
        self.start("worker", "distributed.cli.dask_worker", address, "--nworkers", str(n),
                   "--nthreads", "1", "--no-dashboard", "--death-timeout", "60", env=env)  # fmt: skip
        wait = (
            "from distributed import Client; import sys; "
            "c = Client(sys.argv[1], timeout=60); c.wait_for_workers(int(sys.argv[2]), timeout=60)"
            "; c.close()"
        )
        done = subprocess.run([sys.executable, "-c", wait, address, str(n)],
                              capture_output=True, text=True, timeout=90 * TIMEOUT_SCALE)  # fmt: skip
        assert done.returncode == 0, done.stderr + self.logs()

    @staticmethod
    def _read(info: Path) -> str | None:
        try:
            return str(json.loads(info.read_text())["address"])
        except (OSError, ValueError, KeyError):
            return None

    def logs(self) -> str:
        return "".join(
            f"\n--- {log.name}\n{log.read_text(errors='replace')}" for _, log in self.started
        )

    def stop(self) -> None:
        """SIGTERM to each session (a clean close), then SIGKILL to whatever is left of it."""
        for proc, _ in self.started:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
        for proc, _ in self.started:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=20)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


@pytest.fixture
def dask(tmp_path: Path) -> Iterator[Processes]:
    procs = Processes(tmp_path)
    try:
        yield procs
    finally:
        procs.stop()


@pytest.fixture(scope="module")
def mission(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_mission(tmp_path_factory.mktemp("mission"))


@pytest.fixture(scope="module")
def one_process(mission: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The sweep run in the `iapf` process: the reference."""
    out = tmp_path_factory.mktemp("jobs1")
    done = iapf(str(mission), *SWEEP, "--jobs", "1", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return out


def _rows(folder: Path) -> list[dict[str, str]]:
    with (folder / "sweep.csv").open(encoding="utf-8") as fh:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(fh)]


def _families(folder: Path) -> list[dict[str, Any]]:
    return list(json.loads((folder / "sweep.json").read_text())["families"])


def _backend(folder: Path) -> dict[str, Any]:
    meta = json.loads((folder / "sweep.json").read_text())
    return dict(meta["backend"], jobs=meta["jobs"])


def test_the_one_process_sweep_says_where_it_ran(one_process: Path) -> None:
    assert _backend(one_process) == {"kind": "processes", "jobs": 1}


def test_a_dask_cluster_gives_the_rows_of_one_process(
    dask: Processes, mission: Path, one_process: Path, tmp_path: Path
) -> None:
    address = dask.scheduler()
    dask.workers(address, 2)
    done = iapf(str(mission), *SWEEP, "--scheduler", address, "--out", str(tmp_path / "o"))
    assert done.returncode == 0, done.stderr + dask.logs()
    assert f"on the Dask cluster {address} (2 workers); one process would take" in " ".join(
        done.stdout.split()
    )
    rows = _rows(tmp_path / "o")
    assert len(rows) == 4 and rows == _rows(one_process)  # in job order, run for run
    assert _families(tmp_path / "o") == _families(one_process)
    assert _backend(tmp_path / "o") == {
        "kind": "dask", "address": address, "workers": 2, "threads": 2, "jobs": 2,
    }  # fmt: skip


def test_local_starts_its_own_cluster_of_jobs_workers(
    mission: Path, one_process: Path, tmp_path: Path
) -> None:
    done = iapf(str(mission), *SWEEP, "--scheduler", "local", "--jobs", "2",
                "--out", str(tmp_path / "o"))  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "on a local Dask cluster (2 workers)" in " ".join(done.stdout.split())
    assert _rows(tmp_path / "o") == _rows(one_process)
    assert _backend(tmp_path / "o") == {
        "kind": "dask", "address": "local", "workers": 2, "threads": 2, "jobs": 2,
    }  # fmt: skip


@pytest.mark.parametrize(
    "address",
    ["127.0.0.1:8786", "http://127.0.0.1:8786", "tcp://127.0.0.1", "tcp://127.0.0.1:99999",
     "tcp://:8786", "remote"],
)  # fmt: skip
def test_a_malformed_address_exits_2_naming_it(mission: Path, tmp_path: Path, address: str) -> None:
    done = iapf(str(mission), *SWEEP, "--scheduler", address, "--out", str(tmp_path / "o"))
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and f"--scheduler {address}: expected" in done.stderr


def test_a_port_nobody_listens_on_exits_2_naming_the_address(mission: Path, tmp_path: Path) -> None:
    address = f"tcp://127.0.0.1:{free_tcp_port()}"
    done = iapf(str(mission), *SWEEP, "--scheduler", address, "--out", str(tmp_path / "o"))
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1
    assert f"--scheduler {address}: no Dask scheduler answered within 10 s" in done.stderr


def test_a_scheduler_without_workers_exits_2_saying_so(
    dask: Processes, mission: Path, tmp_path: Path
) -> None:
    address = dask.scheduler()
    done = iapf(str(mission), *SWEEP, "--scheduler", address, "--out", str(tmp_path / "o"))
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1
    assert f"--scheduler {address}: the scheduler has no worker" in done.stderr


def test_a_run_that_raises_on_a_worker_names_its_job(
    dask: Processes, mission: Path, tmp_path: Path
) -> None:
    # a worker with another build of companion first on its path: every run raises
    fake = tmp_path / "other-build" / "companion" / "report"
    fake.mkdir(parents=True)
    (fake.parent / "__init__.py").write_text("")
    (fake / "__init__.py").write_text("")
    (fake / "sweep.py").write_text(
        "from dataclasses import dataclass\n"
        "from typing import Any\n\n\n"
        "@dataclass(frozen=True, slots=True)\n"
        "class Job:\n"
        "    doc: Any\n    source: str\n    density: float\n    seed: int\n    escape: str\n\n\n"
        "def run_one(job: Job) -> Any:\n"
        "    raise RuntimeError('this build cannot fly')\n"
    )
    address = dask.scheduler()
    dask.workers(address, 1, env=dict(os.environ, PYTHONPATH=str(fake.parents[1])))
    done = iapf(str(mission), *SWEEP, "--scheduler", address, "--out", str(tmp_path / "o"))
    assert done.returncode == 1, done.stderr + dask.logs()
    assert done.stderr.count("\n") == 1, done.stderr
    assert re.search(
        r"the run at density 0\.01, seed [12], escape (none|rotating) failed on the Dask "
        rf"cluster {re.escape(address)} \(1 worker\): RuntimeError: this build cannot fly",
        done.stderr,
    ), done.stderr
    assert not (tmp_path / "o" / "sweep.csv").exists()


def _without_dask(*args: str) -> subprocess.CompletedProcess[str]:
    """`iapf sweep` in a Python where `import distributed` fails."""
    code = (
        "import sys; sys.modules['distributed'] = None; from companion.cli import main; "
        "raise SystemExit(main(sys.argv[1:]))"
    )
    return subprocess.run([sys.executable, "-c", code, "sweep", *args], capture_output=True,
                          text=True, cwd=REPO, timeout=110)  # fmt: skip


def test_without_dask_the_process_pool_still_runs(mission: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    done = _without_dask(str(mission), *SWEEP, "--seeds", "1", "--escape", "none",
                         "--jobs", "1", "--out", str(out))  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert len(_rows(out)) == 1


def test_without_dask_a_scheduler_exits_2_with_the_install_line(
    mission: Path, tmp_path: Path
) -> None:
    done = _without_dask(str(mission), *SWEEP, "--scheduler", "local", "--out", str(tmp_path))
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "pip install 'iapf-swarm[dask]'" in done.stderr
