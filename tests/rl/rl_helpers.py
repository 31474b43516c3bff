"""Helpers of the RL tests: a real `pora serve` subprocess on free loopback ports."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

START_LIMIT_S = 300.0  # s a test server may take to load, warm up and answer /readyz
ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Server:
    url: str
    http_port: int
    grpc_port: int
    model: str
    proc: subprocess.Popen | None = None

    def start(self) -> Server:
        cmd = [
            sys.executable,
            "-m",
            "service.cli.main",
            "serve",
            "--model",
            self.model,
            "--host",
            "127.0.0.1",
            "--http-port",
            str(self.http_port),
            "--grpc-port",
            str(self.grpc_port),
            "--threads",
            "1",
            # RL environments step in lockstep and queue on purpose: the length bound alone, as bench/common.py.
            "--queue-wait-factor",
            "0",
        ]
        self.proc = subprocess.Popen(
            cmd,
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            # Its own process group, so `kill` takes the forked server processes with it (see there).
            start_new_session=True,
        )
        # A limit on a hung start, not a speed check: the warm-ups took over 120 s on this 2-core
        # machine at load 15 (two helpers' reports, 17 Dec), so a loaded CI machine gets 300 s.
        deadline = time.monotonic() + START_LIMIT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().decode() if self.proc.stderr else ""
                raise RuntimeError(f"pora serve exited with code {self.proc.returncode}: {err}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"pora serve did not become ready in {START_LIMIT_S:.0f} s")

    def kill(self) -> None:
        """The whole service down at once, as a crash of its machine or container takes it.

        SIGKILL to the parent alone leaves its forked server processes draining (they get SIGTERM on the
        parent's death and finish what they hold), still bound to the ports for as long as that takes: on a
        loaded CI machine a restart 1.5 s later found the REST port taken and exited (code 1).
        """
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)


def make_server(model: str = "kinematic") -> Server:
    http_port, grpc_port = free_port(), free_port()
    return Server(f"http://127.0.0.1:{http_port}", http_port, grpc_port, model)


def build_straight_road(out: Path) -> Path:
    """An 800 m single-lane road with one slow vehicle (6 m/s) ahead of where the AV enters: a
    controller that holds its speed rear-ends it, one that learns to brake does not."""
    import sumo

    out.mkdir(parents=True, exist_ok=True)
    (out / "s.nod.xml").write_text(
        '<nodes><node id="a" x="0" y="0" type="priority"/><node id="b" x="800" y="0" type="priority"/></nodes>\n'
    )
    (out / "s.edg.xml").write_text('<edges><edge id="ab" from="a" to="b" numLanes="1" speed="25"/></edges>\n')
    netconvert = os.path.join(sumo.SUMO_HOME, "bin", "netconvert")
    subprocess.run(
        [
            netconvert,
            "-n",
            str(out / "s.nod.xml"),
            "-e",
            str(out / "s.edg.xml"),
            "-o",
            str(out / "straight.net.xml"),
            "--no-turnarounds",
        ],
        check=True,
        capture_output=True,
    )
    (out / "low.rou.xml").write_text(
        '<routes><vType id="slow" length="4.6" width="1.9" maxSpeed="6" sigma="0"/><route id="r" edges="ab"/>'
        '<vehicle id="leader" type="slow" route="r" depart="0" departSpeed="6"/></routes>\n'
    )
    (out / "scenario.json").write_text(
        '{"name": "straight", "kind": "highway", "holdout": false, "net_file": "straight.net.xml"}\n'
    )
    return out
