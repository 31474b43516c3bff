"""Timing helpers shared by the benchmarks: warm-up, repeats, median/p95, machine facts, output."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "RESULTS_DIR",
    "CpuClock",
    "machine",
    "machine_key",
    "print_table",
    "process_cpu_s",
    "process_tree",
    "start_server",
    "time_call",
    "tree_cpu_s",
    "tree_memory_mib",
    "write_results",
]

RESULTS_DIR = Path(__file__).parent / "results"


def time_call(fn: Callable[[], object], repeats: int = 50, warmup: int = 5) -> dict[str, float]:
    """Wall-clock milliseconds of `fn()`: median, p95, mean, min over `repeats` after `warmup` calls."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t) * 1e3)
    a = np.asarray(samples)
    return {
        "median_ms": float(np.median(a)),
        "p95_ms": float(np.percentile(a, 95)),
        "mean_ms": float(a.mean()),
        "min_ms": float(a.min()),
        "repeats": repeats,
    }


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system, every thread) another process has used so far, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime (fields 14, 15)


def process_tree(pid: int) -> list[int]:
    """`pid` and its descendants (a `pora serve --processes N` parent and its server processes), from /proc."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*/children"):
            with contextlib.suppress(OSError):
                todo += [int(c) for c in task.read_text().split()]
    return out


def tree_cpu_s(pid: int) -> float:
    """CPU seconds the process tree under `pid` has used so far (its live processes)."""
    total = 0.0
    for p in process_tree(pid):
        with contextlib.suppress(OSError):  # exited meanwhile
            total += process_cpu_s(p)
    return total


def tree_memory_mib(pid: int) -> dict[str, float]:
    """The tree's RSS, PSS and peak RSS (VmHWM), each summed over its processes, in MiB.

    RSS counts a page shared by forked processes once in each of them; PSS divides it among them, so
    the PSS sum is what the tree takes from the machine.
    """
    rss = pss = peak = 0.0
    for p in process_tree(pid):
        try:
            for line in Path(f"/proc/{p}/smaps_rollup").read_text().splitlines():
                key, _, val = line.partition(":")
                if key == "Rss":
                    rss += int(val.split()[0]) / 1024
                elif key == "Pss":
                    pss += int(val.split()[0]) / 1024
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                key, _, val = line.partition(":")
                if key == "VmHWM":
                    peak += int(val.split()[0]) / 1024
        except OSError:
            pass
    return {"rss_mib": rss, "pss_mib": pss, "peak_rss_mib": peak, "processes": float(len(process_tree(pid)))}


class CpuClock:
    """Wall time and the CPU time of this process and of a server's process tree, between two reads.

    What a throughput target needs besides latency: a closed loop cannot exceed
    cores / (CPU per request), however the work is scheduled, so the CPU a request costs at
    one client bounds what more clients can gain on this machine.
    """

    def __init__(self, server_pid: int):
        self.server_pid = server_pid
        self._start = self._read()

    def _read(self) -> tuple[float, float, float]:
        return time.perf_counter(), time.process_time(), tree_cpu_s(self.server_pid)

    def cores_busy(self) -> dict[str, float]:
        """Since construction: the cores this process (client) and the server kept busy on average."""
        wall, client, server = (b - a for a, b in zip(self._start, self._read(), strict=True))
        return {"client_cores_busy": client / wall, "server_cores_busy": server / wall}


# The ISA features that decide which kernels oneDNN, OpenBLAS and numba run (and so the speed).
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")


def _cpuinfo() -> dict[str, str]:
    """The first processor's fields of /proc/cpuinfo ('model name', 'vendor_id', 'flags', ...)."""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if not line.strip():
                break
            key, _, value = line.partition(":")
            fields[key.strip()] = value.strip()
    except OSError:
        pass
    return fields


def machine_key(cpu: str, vendor: str, cores: int | None) -> str:
    """A folder name for one kind of machine: 'amd-epyc-2c', 'intel-xeon-2c' (vendor, family, cores)."""
    name = cpu.lower().replace("(r)", " ").replace("(tm)", " ")
    family = next((w for w in ("epyc", "xeon", "ryzen", "core") if w in name.split()), "cpu")
    brand = {"authenticamd": "amd", "genuineintel": "intel"}.get(vendor.lower(), vendor.lower() or "unknown")
    return f"{brand}-{family}-{cores or 0}c"


def machine() -> dict[str, Any]:
    """What a benchmark ran on: CPU model, vendor, the ISA flags that matter, cores, torch threads, load."""
    import torch

    info = _cpuinfo()
    cpu = info.get("model name") or platform.processor() or ""
    vendor = info.get("vendor_id", "")
    flags = set(info.get("flags", "").split())
    cores = os.cpu_count()
    return {
        "cpu": cpu,
        "cpu_vendor": vendor,
        "isa": {f: f in flags for f in ISA_FLAGS},
        "machine_key": machine_key(cpu, vendor, cores),
        "cores": cores,
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        # When and how busy: this VM's speed drifts with whatever else runs on it.
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "load_avg_1_5_15": list(os.getloadavg()),
        "platform": platform.platform(),
    }


def write_results(name: str, payload: dict[str, Any]) -> Path:
    """Write `payload` to bench/results/<machine_key>/<name>.json: one folder per kind of machine,
    since figures from an Intel and an AMD VM are not comparable (compare ratios within one run)."""
    facts = payload.get("machine")
    if not isinstance(facts, dict) or "machine_key" not in facts:
        raise ValueError(f"benchmark {name!r}: payload['machine'] must be bench.common.machine()'s facts")
    folder = RESULTS_DIR / str(facts["machine_key"])
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2) + "\n")
    return path


def print_table(rows: list[dict[str, Any]], columns: list[str]) -> None:
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in columns]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).ljust(w) for c, w in zip(columns, widths, strict=True)))


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 1000 else f"{v:.0f}"
    return "" if v is None else str(v)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(model: str) -> tuple[subprocess.Popen[bytes], int, int]:
    """`pora serve --model MODEL --threads 1 --queue-wait-factor 0` on free loopback ports, once ready."""
    import httpx

    http, grpc = _free_port(), _free_port()
    cmd = [sys.executable, "-m", "service.cli.main", "serve", "--model", model, "--http-port", str(http)]
    # Batch clients (RL environments in lockstep, studies) queue on purpose: the length bound alone, no
    # refusals by expected wait, which are for a planner's latency (docs/server.md).
    cmd += ["--grpc-port", str(grpc), "--threads", "1", "--queue-wait-factor", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ})
    for _ in range(600):
        try:
            if httpx.get(f"http://127.0.0.1:{http}/readyz", timeout=1.0).status_code == 200:
                return proc, http, grpc
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server did not become ready")
