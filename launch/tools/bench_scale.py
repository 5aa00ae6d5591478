"""Cost per agent (`falconet bench scale`): distributed echo and herding runs at growing team sizes, on this host
or over K network namespaces (`--hosts K`), with decisions/s, CPU per decision of each kind of process, the
resident memory of every agent process, the store's CPU and the replicas' lag, against the acceptance limits
(CPU per decision at the largest team at most CPU_RATIO_LIMIT times the smallest team's, agent RSS at most
RSS_LIMIT_MB). docs/performance.md, "Scaling the team", explains the numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from launch.tools.bench_bus import _cpu_s, _machine, _role
from policy_store import aot

DEFAULT_AGENTS = (4, 8, 16, 32)
DOMAINS = ("echo", "herding")
DEFAULT_TRIALS = {"echo": 200, "herding": 20}  # echo trials are 10 steps; herding 60 on 16 x 16, more on bigger fields
CPU_RATIO_LIMIT = 1.5  # CPU per decision at the largest team / at the smallest, at most
RSS_LIMIT_MB = 80.0  # resident memory of one agent process, at most
SAMPLE_S = 0.2  # how often the sampler reads /proc


def _children() -> list[int]:
    """The pids of this process's children (the launcher's children: router-side processes of the run)."""
    me, pids = os.getpid(), []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == me:
                    pids.append(int(entry.name))
            except (OSError, IndexError, ValueError):
                continue
    return pids


def _memory_mb(pid: int) -> tuple[float, float] | None:
    """(RSS, USS) of a process in MB from /proc/PID/smaps_rollup: resident memory, and the part of it no other
    process shares (its private pages: what the process itself adds); None if it is gone."""
    try:
        kb = {
            parts[0].rstrip(":"): int(parts[1])
            for parts in (line.split() for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:])
            if len(parts) >= 2 and parts[1].isdigit()
        }
    except OSError:
        return None
    if "Rss" not in kb:
        return None
    return kb["Rss"] / 1024, (kb.get("Private_Clean", 0) + kb.get("Private_Dirty", 0)) / 1024


class _Sampler:
    """Reads /proc every SAMPLE_S seconds while a run goes: each child's peak RSS and USS by role, and each
    process's CPU (user + system) with the env steps and decisions of the world's rows file. The CPU window runs
    from the first sample after the world's first trial row to the last sample at which every process of the
    first one was still there (they exit right after the last trial), so the CPU and the decisions counted
    cover the same steps."""

    def __init__(self, rows: Path) -> None:
        self.rows = rows
        self.peak: dict[int, tuple[str, float, float]] = {}  # pid -> role, peak RSS, peak USS (MB)
        self._start: _Sample | None = None
        self._end: _Sample | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _counts(self) -> tuple[int, int, int]:
        """(trial rows, env steps, decisions) of the rows file so far (complete lines only)."""
        try:
            data = self.rows.read_bytes()
        except OSError:
            return 0, 0, 0
        rows = [json.loads(line) for line in data[: data.rfind(b"\n") + 1].decode().splitlines() if line.strip()]
        return len(rows), sum(int(r["steps"]) for r in rows), sum(int(r.get("decisions", 0)) for r in rows)

    def _watch(self) -> None:
        while not self._stop.wait(SAMPLE_S):
            cpu: dict[int | str, tuple[str, float]] = {}
            for pid in _children():
                memory, used = _memory_mb(pid), _cpu_s(pid)
                if memory is None or used is None:
                    continue
                role = _role(pid)  # read again each time: a child just forked still shows the launcher's command
                _, rss, uss = self.peak.get(pid, (role, 0.0, 0.0))
                self.peak[pid] = (role, max(rss, memory[0]), max(uss, memory[1]))
                cpu[pid] = (role, used)
            cpu["self"] = ("router", _cpu_s("self") or 0.0)
            rows, steps, decisions = self._counts()
            sample = _Sample(cpu, steps, decisions, time.perf_counter())
            if self._start is None:
                if rows:
                    self._start = sample
            elif self._start.cpu.keys() <= cpu.keys():
                self._end = sample

    def window(self) -> dict[str, Any]:
        """CPU seconds by role, wall seconds, env steps and decisions of the window; {} if it is empty."""
        start, end = self._start, self._end
        if start is None or end is None or end.decisions <= start.decisions:
            return {}
        used: dict[str, float] = {}
        for pid, (role, before) in start.cpu.items():
            used[role] = used.get(role, 0.0) + end.cpu[pid][1] - before
        return {
            "cpu_s": used,
            "wall_s": end.time - start.time,
            "steps": end.steps - start.steps,
            "decisions": end.decisions - start.decisions,
        }

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


@dataclasses.dataclass(frozen=True)
class _Sample:
    cpu: dict[int | str, tuple[str, float]]  # pid (or "self") -> role, CPU seconds
    steps: int
    decisions: int
    time: float


def _domain_options(domain: str, agents: int) -> dict[str, Any]:
    if domain == "echo":
        return {"n_agents": agents}
    from launch.tools.scale import world_options

    return world_options(domain, agents)


def hosts_available() -> bool:
    """Whether this build spreads agents over network namespaces (DistributedOptions has `hosts`)."""
    from launch.distributed import DistributedOptions

    return "hosts" in {f.name for f in dataclasses.fields(DistributedOptions)}


def bench_run(domain: str, agents: int, trials: int, out: Path, hosts: int = 1) -> dict[str, Any]:
    """One distributed run (replica mode, the defaults) of `domain` with `agents` agents, on this host or over
    `hosts` namespaces, and its cost: decisions/s, CPU per decision by kind of process between the first and
    the last trial row ("router": this process, the embedded router and the launcher), peak RSS and USS per process,
    the store's share of a core, and the replicas' lag at predict time."""
    from launch.config import RunConfig
    from launch.distributed import DistributedOptions, rows_path, run_distributed
    from launch.tools.scale import pinned_params

    tag = f"{domain}{agents}h{hosts}"
    config = RunConfig(
        domain,
        trials=trials,
        seeds=1,
        mode="distributed",
        out=str(out / tag),
        domain_options=_domain_options(domain, agents),
        param_overrides=pinned_params(domain),
    )
    spread: dict[str, Any] = {"hosts": hosts} if hosts > 1 else {}
    options = DistributedOptions(run=f"bench{tag}", log_level="WARNING", **spread)
    sampler = _Sampler(rows_path(Path(config.out), f"{options.run}-s0"))
    try:
        _, summaries = run_distributed(config, options, stream=io.StringIO())
    finally:
        sampler.close()
    s = summaries[0]
    w = sampler.window()
    cpu_ms = {f"{k}_ms": 1e3 * v / w["decisions"] for k, v in w["cpu_s"].items()} if w else {}
    if cpu_ms:
        cpu_ms["total_ms"] = sum(cpu_ms.values())
    memory: dict[str, list[tuple[float, float]]] = {}
    for role, rss, uss in sampler.peak.values():
        memory.setdefault(role, []).append((rss, uss))
    replica = s.get("replica", {})
    lags = [a["lag"] for a in replica.values() if a.get("lag")]
    return {
        "domain": domain,
        "agents": agents,
        "hosts": hosts,
        "trials": trials,
        "domain_options": config.domain_options,
        "missing": s["missing"],
        "decisions_per_s": s["decisions_per_s"],
        "env_steps_per_s": s["env_steps_per_s"],
        "cpu_per_decision": cpu_ms,
        "store_cores": w["cpu_s"].get("store", 0.0) / w["wall_s"] if w.get("wall_s") else None,
        "memory_mb": {
            role: {
                "rss_mean": float(np.mean([m[0] for m in v])),
                "rss_max": float(np.max([m[0] for m in v])),
                "uss_mean": float(np.mean([m[1] for m in v])),
                "uss_max": float(np.max([m[1] for m in v])),
                "processes": len(v),
            }
            for role, v in memory.items()
        },
        "replica_lag": {
            "p50_max": max((lag["p50"] for lag in lags), default=None),
            "p99_max": max((lag["p99"] for lag in lags), default=None),
            "max": max((lag["max"] for lag in lags), default=None),
            "wait_share_mean": float(np.mean([a["wait_share"] for a in replica.values()])) if replica else None,
            # what each replica receives a step: its share of the agent's CPU grows with the team
            "deltas_per_step": (
                float(np.mean([a.get("deltas", 0) for a in replica.values()])) / s["env_steps"]
                if replica and s.get("env_steps")
                else None
            ),
        },
    }


def acceptance(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per domain and host count: CPU per decision at the largest team over that at the smallest (limit
    CPU_RATIO_LIMIT), and the largest agent RSS of all its runs (limit RSS_LIMIT_MB)."""
    checks = []
    for key in sorted({(r["domain"], r["hosts"]) for r in runs}):
        group = sorted((r for r in runs if (r["domain"], r["hosts"]) == key), key=lambda r: r["agents"])
        small, large = group[0], group[-1]
        if large is not small and small["cpu_per_decision"] and large["cpu_per_decision"]:
            ratio = large["cpu_per_decision"]["total_ms"] / small["cpu_per_decision"]["total_ms"]
            checks.append(
                {
                    "domain": key[0],
                    "hosts": key[1],
                    "check": f"CPU per decision, {large['agents']} / {small['agents']} agents",
                    "value": ratio,
                    "limit": CPU_RATIO_LIMIT,
                    "ok": ratio <= CPU_RATIO_LIMIT,
                }
            )
        peaks = [r["memory_mb"]["agents"]["rss_max"] for r in group if "agents" in r["memory_mb"]]
        if peaks:
            checks.append(
                {
                    "domain": key[0],
                    "hosts": key[1],
                    "check": "agent RSS (MB), largest process",
                    "value": max(peaks),
                    "limit": RSS_LIMIT_MB,
                    "ok": max(peaks) <= RSS_LIMIT_MB,
                }
            )
    return checks


def bench_scale(
    agents: tuple[int, ...], domains: tuple[str, ...], trials: dict[str, int], hosts: int = 1
) -> dict[str, Any]:
    """Every (domain, team size) run, on this host or over `hosts` namespaces (one host, with a note, when this
    build has no namespaces), and the acceptance checks."""
    machine = _machine()
    _, reason = aot.ensure_built()  # as the launcher does before its agents start
    if os.environ.get(aot.ENV_MODE) == "jit":
        reason = f"{aot.ENV_MODE}=jit"
    kernels = f"numba JIT ({reason})" if reason else "ahead-of-time module"
    note = ""
    if hosts > 1 and not hosts_available():
        note = f"--hosts {hosts}: this build has no network namespaces (DistributedOptions.hosts); ran on one host"
        hosts = 1
    runs = []
    with tempfile.TemporaryDirectory(prefix="falconet-bench-scale-") as tmp:
        for domain in domains:
            for n in agents:
                runs.append(bench_run(domain, n, trials[domain], Path(tmp), hosts))
    placement = f"agents over {hosts} network namespaces" if hosts > 1 else "every process on this host"
    return {
        "placement": placement,
        "note": note,
        "kernels": kernels,
        "runs": runs,
        "acceptance": acceptance(runs),
        "machine": machine,
    }


def format_scale(result: dict[str, Any]) -> str:
    """The table of `falconet bench scale`, the acceptance lines after it."""
    lines = [f"placement: {result['placement']}" + (f" ({result['note']})" if result["note"] else "")]
    lines.append(f"agent kernels: {result['kernels']}")
    lines.append(
        "domain   agents | decisions/s | CPU ms per decision: agents  world  store router  total | "
        "agent MB: RSS mean/max, USS mean | store cores | lag p99/max | deltas/step | waits | missing"
    )
    for r in result["runs"]:
        c, mem, lag = r["cpu_per_decision"], r["memory_mb"].get("agents", {}), r["replica_lag"]
        cpu = " ".join(f"{c.get(k + '_ms', 0.0):6.3f}" for k in ("agents", "world", "store", "router", "total"))
        store = "   n/a" if r["store_cores"] is None else f"{r['store_cores']:6.2f}"
        lag_text = "n/a" if lag["max"] is None else f"{lag['p99_max']:g}/{lag['max']:g}"
        per_step = "n/a" if lag.get("deltas_per_step") is None else f"{lag['deltas_per_step']:.2f}"
        waits = "n/a" if lag.get("wait_share_mean") is None else f"{100 * lag['wait_share_mean']:.1f}%"
        lines.append(
            f"{r['domain']:<8} {r['agents']:>6} | {r['decisions_per_s']:11,.0f} | {' ' * 20}{cpu} | "
            f"{mem.get('rss_mean', 0.0):12.1f}/{mem.get('rss_max', 0.0):5.1f}, {mem.get('uss_mean', 0.0):5.1f} | {store:>11} | {lag_text:>11} | "
            f"{per_step:>11} | {waits:>5} | {r['missing']:>7}"
        )
    lines.append("")
    lines.append("acceptance")
    for a in result["acceptance"]:
        verdict = "PASS" if a["ok"] else "FAIL"
        lines.append(
            f"  {a['domain']:<8} {a['check']:<36} {a['value']:7.2f} (limit {a['limit']:g}): {verdict}"
            + (f" [{a['hosts']} hosts]" if a["hosts"] > 1 else "")
        )
    lines.append(f"machine: {result['machine']}")
    return "\n".join(lines)


def scale_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="falconet bench scale",
        description="Cost per agent of distributed echo and herding runs at growing team sizes (docs/performance.md).",
    )
    p.add_argument("--agents", type=int, nargs="+", default=list(DEFAULT_AGENTS), help="team sizes (default 4 8 16 32)")
    p.add_argument("--domains", nargs="+", choices=DOMAINS, default=list(DOMAINS), help="default: echo herding")
    p.add_argument("--trials", type=int, default=None, help="trials per run (default: echo 200, herding 20)")
    p.add_argument(
        "--hosts", type=int, default=1, metavar="K", help="spread the agents over K network namespaces (needs root)"
    )
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the numbers to FILE")
    args = p.parse_args(argv)
    if any(n < 1 for n in args.agents) or (args.trials is not None and args.trials < 2) or args.hosts < 1:
        raise ValueError("--agents and --hosts must be positive and --trials at least 2")
    trials = {d: args.trials or DEFAULT_TRIALS[d] for d in DOMAINS}
    result = bench_scale(tuple(args.agents), tuple(args.domains), trials, args.hosts)
    print(format_scale(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0
