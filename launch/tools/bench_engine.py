"""Engine benchmark (`falconet bench engine`): falconet's CognitiveField against artlib's TD_FALCON.

Both engines hold the same N committed nodes, and one caller in one thread times predicts and learns per
second on each (`bench_engine` says what exactly is timed); artlib is imported only when its rows are built,
and installed with pip on demand. docs/performance.md has the numbers.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any, NamedTuple

import numpy as np

from policy_store.field import CognitiveField
from policy_store.params import FieldParams

STATE_DIM = 21
N_ACTIONS = 5
PARAMS = FieldParams(rho=(0.999, 0.2, 0.5))  # both engines; state vigilance 0.999 keeps random states apart
LEARN_Q_JITTER = 0.1  # a timed learn presents q = node value +- this
POOL = 4096  # distinct inputs cycled through by each timed loop
REPEATS = 5  # timing windows per measurement
ARTLIB_REQUIREMENT = "artlib==0.1.12"
DEFAULT_NODES = (100, 1000, 10000)


class Nodes(NamedTuple):
    """The committed nodes of a field: states (N, STATE_DIM), action indices (N,), values q (N,)."""

    states: np.ndarray
    actions: np.ndarray
    values: np.ndarray


def bench_engine(
    node_counts: tuple[int, ...] = DEFAULT_NODES,
    seconds: float = 1.0,
    artlib: bool = True,
    install: bool = True,
    seed: int = 0,
) -> list[dict]:
    """Predicts/s and learns/s of falconet (and artlib) at each node count; one row per count.

    For every node count N both engines hold the same N committed nodes: distinct random states (21 dims,
    uniform in [0, 1]), a random one-hot action out of 5 and a random value q in [0, 1]. falconet grows its
    field by learning such states with state vigilance 0.999 until it holds N nodes; artlib gets the templates
    of that field, which its FuzzyART modules complement-code (42 state, 10 action and 2 reward dims) as they
    require. What is timed (calls per second of one caller, one thread):

    - predict: Q for all 5 actions of a fresh random state. falconet: `CognitiveField.predict(state)`; artlib:
      `TD_FALCON.get_actions_and_rewards(state, eye(5))`.
    - learn: one learning presentation that revisits a known state, the common TD-FALCON update: the state and
      action of a random node, with q = that node's value +- 0.1. It runs the whole resonance search over the N
      nodes and updates the resonating node, so the node count does not change (the rows record it after
      timing). falconet: `CognitiveField.learn(state, action, q)`; artlib: `TD_FALCON.partial_fit` with one
      sample.

    Inputs are prepared beforehand in each engine's own format (artlib's complement coding is not timed). A
    measurement runs up to REPEATS windows of seconds / REPEATS each, each window making at least one call, and
    starts no window once `seconds` have passed; the reported rate is the median of the windows' rates.

    Args:
        node_counts: numbers of committed nodes, each >= 1.
        seconds: time budget of one measurement (one engine, one operation), in seconds, > 0.
        artlib: also measure artlib's TD_FALCON (imported, and installed if `install`, on demand).
        install: allow `pip install artlib==0.1.12` when artlib is missing.
        seed: seed of the random nodes and inputs.

    Row keys: nodes; falconet_/artlib_ + build_s (seconds to build the N nodes), predict_per_s, predict_calls,
    learn_per_s, learn_calls, nodes_after_learn; predict_ratio and learn_ratio (falconet / artlib);
    artlib_version; artlib_skipped (None, or why the artlib values are None). Progress goes to stderr.
    """
    counts = tuple(node_counts)
    if not counts or any(isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1 for n in counts):
        raise ValueError(f"node_counts must be positive ints, got {node_counts!r}")
    if not seconds > 0:
        raise ValueError(f"seconds must be > 0, got {seconds!r}")
    art, skipped = _import_artlib(install) if artlib else (None, "disabled (artlib=False, --no-artlib)")
    if skipped is not None:
        _log(f"artlib rows skipped: {skipped}")
    version = None if art is None else getattr(art, "__version__", "unknown")
    if version not in (None, ARTLIB_REQUIREMENT.split("==")[1]):
        _log(f"warning: measuring artlib {version}, not {ARTLIB_REQUIREMENT}")
    rows = []
    for n in counts:
        rng = np.random.default_rng((seed, int(n)))
        falconet_row, nodes = _bench_falconet(int(n), seconds, rng)
        row: dict[str, Any] = {"nodes": int(n), **falconet_row}
        if art is None:
            row.update(_skipped_artlib(skipped))
        else:
            row.update(_bench_artlib(art, nodes, seconds, rng), artlib_version=version)
        for op in ("predict", "learn"):
            theirs = row[f"artlib_{op}_per_s"]
            row[f"{op}_ratio"] = None if theirs is None else row[f"falconet_{op}_per_s"] / theirs
        rows.append(row)
    return rows


def format_engine_table(rows: list[dict]) -> str:
    """The rows of bench_engine as a plain-text table, with notes and a line naming the machine."""
    header = ("nodes", "falconet predict/s", "artlib predict/s", "ratio", "falconet learn/s", "artlib learn/s", "ratio")
    body = [
        (
            f"{r['nodes']:,}",
            _fmt_rate(r["falconet_predict_per_s"]),
            _fmt_rate(r["artlib_predict_per_s"]),
            _fmt_ratio(r["predict_ratio"]),
            _fmt_rate(r["falconet_learn_per_s"]),
            _fmt_rate(r["artlib_learn_per_s"]),
            _fmt_ratio(r["learn_ratio"]),
        )
        for r in rows
    ]
    widths = [max(len(line[i]) for line in (header, *body)) for i in range(len(header))]
    lines = [" | ".join(cell.rjust(w) for cell, w in zip(line, widths)) for line in (header, *body)]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    lines.append(f"rates: calls/s, median of up to {REPEATS} timing windows; ratio = falconet / artlib")
    versions = sorted({r["artlib_version"] for r in rows if r["artlib_version"]})
    if versions:
        lines.append(f"artlib {', '.join(versions)} (TD_FALCON over FuzzyART modules)")
    reasons: dict[str, list[str]] = {}
    for r in rows:
        if r["artlib_skipped"]:
            reasons.setdefault(r["artlib_skipped"], []).append(f"{r['nodes']:,}")
    for reason, nodes in reasons.items():
        lines.append(f"artlib skipped at {', '.join(nodes)} nodes: {reason}")
    m = machine_info()
    lines.append(
        f"machine: {m['platform']}; CPU {m['cpu']}, {m['cores']} logical cores; "
        f"numpy {m['numpy']}; Python {m['python']}"
    )
    return "\n".join(lines)


def engine_main(argv: list[str] | None = None) -> int:
    """`falconet bench engine`: run bench_engine, print the table to stdout (progress to stderr)."""
    parser = argparse.ArgumentParser(
        prog="falconet bench engine",
        description="Predict and learn rates of falconet's field against artlib's TD_FALCON at equal node counts.",
    )
    parser.add_argument(
        "--nodes",
        type=_positive_int,
        nargs="+",
        default=list(DEFAULT_NODES),
        metavar="N",
        help="node counts to measure (default: %(default)s)",
    )
    parser.add_argument(
        "--seconds",
        type=_positive_float,
        default=1.0,
        help="time budget per measurement, in seconds (default: %(default)s)",
    )
    parser.add_argument("--no-artlib", action="store_true", help="measure falconet only")
    parser.add_argument("--no-install", action="store_true", help="do not pip-install artlib when it is missing")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random nodes (default: %(default)s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="also write the rows to FILE as JSON")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    rows = bench_engine(
        tuple(args.nodes), args.seconds, artlib=not args.no_artlib, install=not args.no_install, seed=args.seed
    )
    print(format_engine_table(rows))
    _log(f"bench took {time.perf_counter() - start:.1f} s")
    if args.json is not None:
        try:
            args.json.write_text(json.dumps(rows, indent=2) + "\n")
        except OSError as exc:
            _log(f"error: cannot write {args.json}: {exc}")
            return 1
        _log(f"rows written to {args.json}")
    return 0


def machine_info() -> dict[str, Any]:
    """Platform, CPU model (from /proc/cpuinfo when present), logical cores, numpy and Python versions."""
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {
        "platform": platform.platform(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


# ---------------------------------------------------------------------------------------------------- falconet


def _bench_falconet(n: int, seconds: float, rng: np.random.Generator) -> tuple[dict[str, Any], Nodes]:
    """Build a field of n nodes and time it: (the row entries, the nodes as built)."""
    t0 = time.perf_counter()
    field = CognitiveField(STATE_DIM, N_ACTIONS, PARAMS)
    while field.n_nodes < n:
        field.learn(rng.random(STATE_DIM), int(rng.integers(N_ACTIONS)), float(rng.random()))
    build_s = time.perf_counter() - t0
    ws, wa, _ = field.templates()
    nodes = Nodes(ws, wa.argmax(axis=1), field.node_values())
    states = rng.random((POOL, STATE_DIM))
    picks = rng.integers(n, size=POOL)
    learn_states = nodes.states[picks]
    actions = [int(a) for a in nodes.actions[picks]]
    qs = [float(q) for q in _jittered(nodes.values[picks], rng)]

    def predict(k: int) -> None:
        field.predict(states[k % POOL])

    def learn(k: int) -> None:
        i = k % POOL
        field.learn(learn_states[i], actions[i], qs[i])

    predict_per_s, predict_calls = _rate(predict, seconds)
    learn_per_s, learn_calls = _rate(learn, seconds)
    _log(f"N={n:,} falconet: build {build_s:.2f} s, {predict_per_s:,.0f} predicts/s, {learn_per_s:,.0f} learns/s")
    return {
        "falconet_build_s": build_s,
        "falconet_predict_per_s": predict_per_s,
        "falconet_predict_calls": predict_calls,
        "falconet_learn_per_s": learn_per_s,
        "falconet_learn_calls": learn_calls,
        "falconet_nodes_after_learn": field.n_nodes,
    }, nodes


# ---------------------------------------------------------------------------------------------------- artlib


def _import_artlib(install: bool) -> tuple[ModuleType | None, str | None]:
    """(artlib, None), installing it with pip first when missing and allowed; or (None, why it is unavailable)."""
    try:
        return importlib.import_module("artlib"), None
    except ModuleNotFoundError as exc:
        if not install:
            return None, f"artlib is not installed ({exc}); install it with: pip install {ARTLIB_REQUIREMENT}"
    except Exception as exc:  # a broken install can fail in many ways; the bench still reports falconet
        return None, f"import artlib failed: {type(exc).__name__}: {exc}"
    cmd = [sys.executable, "-m", "pip", "install", ARTLIB_REQUIREMENT]
    _log(f"artlib is not installed; installing it: {' '.join(cmd)}")
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if proc.returncode != 0:
        tail = proc.stdout.strip().splitlines()[-1:] or ["no output"]
        return None, f"pip install {ARTLIB_REQUIREMENT} failed (exit {proc.returncode}: {tail[0]})"
    importlib.invalidate_caches()
    try:
        return importlib.import_module("artlib"), None
    except Exception as exc:
        return None, f"import artlib failed after pip install: {type(exc).__name__}: {exc}"


def _bench_artlib(art: ModuleType, nodes: Nodes, seconds: float, rng: np.random.Generator) -> dict[str, Any]:
    """Build a TD_FALCON holding `nodes` and time it; the artlib row entries."""
    n = len(nodes.values)
    t0 = time.perf_counter()
    falcon = _falcon_holding(art, nodes)
    build_s = time.perf_counter() - t0
    fusion = falcon.fusion_art
    picks = rng.integers(n, size=POOL)
    s, a, r = falcon.prepare_data(
        nodes.states[picks], np.eye(N_ACTIONS)[nodes.actions[picks]], _jittered(nodes.values[picks, None], rng)
    )
    learn_args = [(s[i : i + 1], a[i : i + 1], r[i : i + 1]) for i in range(POOL)]
    states = fusion.modules[0].prepare_data(rng.random((POOL, STATE_DIM)))
    action_space = np.eye(N_ACTIONS)

    def predict(k: int) -> None:
        falcon.get_actions_and_rewards(states[k % POOL], action_space)

    def learn(k: int) -> None:
        falcon.partial_fit(*learn_args[k % POOL])

    predict(0)  # first calls outside the timing (numba compiles on first use)
    learn(0)
    predict_per_s, predict_calls = _rate(predict, seconds)
    learn_per_s, learn_calls = _rate(learn, seconds)
    _log(f"N={n:,} artlib:   build {build_s:.2f} s, {predict_per_s:,.1f} predicts/s, {learn_per_s:,.1f} learns/s")
    return {
        "artlib_build_s": build_s,
        "artlib_predict_per_s": predict_per_s,
        "artlib_predict_calls": predict_calls,
        "artlib_learn_per_s": learn_per_s,
        "artlib_learn_calls": learn_calls,
        "artlib_nodes_after_learn": fusion.n_clusters,
        "artlib_skipped": None,
    }


def _falcon_holding(art: ModuleType, nodes: Nodes) -> Any:
    """An artlib TD_FALCON holding `nodes`, with the vigilance, alpha, beta and gamma of PARAMS.

    The first node goes through `partial_fit` (which sets the model up); every later one is committed with
    artlib's own commit step, `add_weight(new_weight(x))`, which is what `step_fit` does once its search has
    rejected every node, as it does for distinct states at state vigilance 0.999. Skipping that search gives
    the same weights, labels and predictions as fitting the nodes one by one (tests/test_bench_smoke.py checks
    this) at a fraction of the cost: the search visits every node and FusionART rebuilds its list of all
    weights at each visit, so one committing `partial_fit` costs O(N^2) (about 150 s at 10,000 nodes) and
    fitting N nodes O(N^3) (about 190 s for 1,000 nodes).
    """
    p = PARAMS
    modules = [
        art.FuzzyART(rho=float(rho), alpha=float(alpha), beta=float(p.beta)) for rho, alpha in zip(p.rho, p.alpha)
    ]
    for module, dim in zip(modules, (STATE_DIM, N_ACTIONS, 1)):
        module.set_data_bounds(np.zeros(dim), np.ones(dim))
    gamma_sa = p.gamma[0] + p.gamma[1]  # artlib wants gammas summing to 1; prediction ignores gamma_R anyway
    falcon = art.TD_FALCON(
        *modules,
        gamma_values=[p.gamma[0] / gamma_sa, p.gamma[1] / gamma_sa, 0.0],
        channel_dims=[2 * STATE_DIM, 2 * N_ACTIONS, 2],
    )
    s, a, r = falcon.prepare_data(nodes.states, np.eye(N_ACTIONS)[nodes.actions], nodes.values[:, None])
    fusion = falcon.fusion_art
    falcon.partial_fit(s[:1], a[:1], r[:1])
    for x in fusion.join_channel_data([s[1:], a[1:], r[1:]]):
        fusion.add_weight(fusion.new_weight(x, fusion.params))
    fusion.labels_ = np.arange(len(s))
    return falcon


def _skipped_artlib(reason: str | None) -> dict[str, Any]:
    keys = ("build_s", "predict_per_s", "predict_calls", "learn_per_s", "learn_calls", "nodes_after_learn")
    return {**{f"artlib_{k}": None for k in keys}, "artlib_version": None, "artlib_skipped": reason}


# ---------------------------------------------------------------------------------------------------- helpers


def _rate(call: Callable[[int], None], seconds: float) -> tuple[float, int]:
    """(median calls/s over the timing windows, total calls) of call(0), call(1), ... (see the module doc)."""
    window = seconds / REPEATS
    rates: list[float] = []
    k = 0
    start = time.perf_counter()
    while len(rates) < REPEATS and (not rates or time.perf_counter() - start < seconds):
        calls, t0 = 0, time.perf_counter()
        while True:
            call(k)
            k += 1
            calls += 1
            elapsed = time.perf_counter() - t0
            if elapsed >= window:
                break
        rates.append(calls / elapsed)
    return statistics.median(rates), k


def _jittered(q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """q +- LEARN_Q_JITTER (uniform), clipped to [0, 1]."""
    return np.clip(q + rng.uniform(-LEARN_Q_JITTER, LEARN_Q_JITTER, q.shape), 0.0, 1.0)


def _fmt_rate(rate: float | None) -> str:
    if rate is None:
        return "skipped"
    return f"{rate:,.0f}" if rate >= 100 else f"{rate:.1f}"


def _fmt_ratio(ratio: float | None) -> str:
    return "-" if ratio is None else f"{ratio:,.0f}x" if ratio >= 10 else f"{ratio:.1f}x"


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)
