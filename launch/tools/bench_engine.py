"""Engine benchmark (`falconet bench engine`): the field's per-operation cost against a one-pass limit and artlib.

For every configuration and node count N the field holds N committed nodes, loaded from their templates: a
state, a one-hot action out of 5 and a value q in [0, 1] each. The configurations:
- generic: FieldParams with state vigilance 0.999 (distinct states stay apart), uniform random states of 21
  dims; artlib's TD_FALCON holds the same nodes (complement-coded by its FuzzyART modules).
- minefield: the minefield FieldParams of launch/config.py; 18-dim states shaped like the minefield's (five
  complement-coded sonar readings 1/d, a one-hot 8-way bearing).
- herding: the herding FieldParams (vigilance 1, prediction vigilance 1 on state and action, 'state_action'
  overwrite); 21-dim states shaped like the NAM state (two complement-coded distances 1/(1 + d), a one-hot
  8-way and a one-hot 9-way bearing, either possibly all zeros); the nodes are distinct (state, action) pairs.
- herding-default: the same nodes and states under the herding run default (launch/config.py, DOMAIN_PARAMS:
  state vigilance 0.85 when learning and predicting, nodes whose value moves), where no exact-state index
  applies and a predict is a resonance search per action.

What is timed (CPU time of this process per call, one thread):
- predict: Q for all 5 actions of a fresh random state of the configuration's kind.
- learn: one learning presentation that revisits a known node: its state and action, with q = its value +- 0.1.
  It runs the whole resonance search and updates (or overwrites) the node, so the node count does not change
  (the rows record it after timing).
- limit: one compiled pass that reads every template weight of the field once (`kernels.read_all`), the
  floor for an operation that looks at the whole field; predict / limit and learn / limit are the ratios.
- with --reference, the same predict and learn on the numpy implementation (policy_store/field_reference.py)
  holding the same nodes; speedup = reference / compiled.
- artlib (generic configuration, up to ARTLIB_MAX_NODES nodes): `TD_FALCON.get_actions_and_rewards(state,
  eye(5))` and `TD_FALCON.partial_fit` with one sample, inputs prepared beforehand in its own format.

A measurement runs batches of calls, doubling the batch until one takes a millisecond, then up to REPEATS
windows of seconds / REPEATS each (at least one batch each, no new window once `seconds` have passed); the
reported time is the median of the windows' per-call times. The calls go to the bound methods directly, their
arguments prepared beforehand; the loop around them (an iterator step and the argument unpacking, about 20 ns
a call) is in the times. CPU time rather than wall time keeps the other
load of a shared machine out of the numbers as far as it can be kept out (caches and memory bandwidth are
still shared).

artlib is imported only when its rows are built, and installed with pip on demand.
"""

from __future__ import annotations

import argparse
import importlib
import itertools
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

import numba
import numpy as np

from launch.config import DOMAIN_PARAMS, HERDING_EXACT_TABLE
from policy_store import aot, kernels
from policy_store.field import SNAPSHOT_FORMAT, SNAPSHOT_VERSION, CognitiveField, seal
from policy_store.field_reference import NumpyField
from policy_store.params import FieldParams

STATE_DIM = 21  # of the generic configuration (and of artlib's fields)
N_ACTIONS = 5
PARAMS = FieldParams(rho=(0.999, 0.2, 0.5))  # generic, both engines; state vigilance 0.999 keeps states apart
LEARN_Q_JITTER = 0.1  # a timed learn presents q = node value +- this
POOL = 4096  # distinct inputs cycled through by each timed loop
REPEATS = 5  # timing windows per measurement
ARTLIB_REQUIREMENT = "artlib==0.1.12"
ARTLIB_MAX_NODES = 10_000  # artlib takes seconds per call beyond this
DEFAULT_NODES = (100, 1000, 10000, 100000)
HERDING_DISTANCES = 20  # distances 0..19 in the herding-like states


class Nodes(NamedTuple):
    """The committed nodes of a field: states (N, state_dim), action indices (N,), values q (N,)."""

    states: np.ndarray
    actions: np.ndarray
    values: np.ndarray


def _uniform_states(rng: np.random.Generator, k: int) -> np.ndarray:
    return rng.random((k, STATE_DIM))


def _minefield_states(rng: np.random.Generator, k: int) -> np.ndarray:
    sonar = 1.0 / rng.integers(1, 17, (k, 5))
    out = np.zeros((k, 18))
    out[:, 0:10:2], out[:, 1:10:2] = sonar, 1.0 - sonar
    out[np.arange(k), 10 + rng.integers(0, 8, k)] = 1.0
    return out


def _herding_state(codes: np.ndarray) -> np.ndarray:
    """NAM-like states from integer codes (k, 4): target distance, target bearing (8 = none), other distance,
    other bearing (9 = none)."""
    k = len(codes)
    out = np.zeros((k, 21))
    rows = np.arange(k)
    for first, distance, bearing, n_bearings in ((0, 0, 1, 8), (10, 2, 3, 9)):
        d = 1.0 / (1.0 + codes[:, distance])
        out[:, first], out[:, first + 1] = d, 1.0 - d
        some = codes[:, bearing] < n_bearings
        out[rows[some], first + 2 + codes[some, bearing]] = 1.0
    return out


def _herding_states(rng: np.random.Generator, k: int) -> np.ndarray:
    return _herding_state(np.stack([rng.integers(0, n, k) for n in _HERDING_CODES], axis=1))


_HERDING_CODES = (HERDING_DISTANCES, 9, HERDING_DISTANCES, 10)


class Config(NamedTuple):
    """A benchmark configuration: the field parameters, its dimensions and how its states are drawn."""

    params: FieldParams
    state_dim: int
    states: Callable[[np.random.Generator, int], np.ndarray]


CONFIGS = {
    "generic": Config(PARAMS, STATE_DIM, _uniform_states),
    "minefield": Config(FieldParams().replace(**DOMAIN_PARAMS["minefield"]), 18, _minefield_states),
    # the exact table (--preset exact-table), on which the herding numbers of docs/performance.md were measured
    "herding": Config(FieldParams().replace(**HERDING_EXACT_TABLE), 21, _herding_states),
    "herding-default": Config(FieldParams().replace(**DOMAIN_PARAMS["herding"]), 21, _herding_states),
}
HERDING_PAIRS = ("herding", "herding-default")  # the configurations whose nodes are distinct (state, action) pairs


def bench_engine(
    node_counts: tuple[int, ...] = DEFAULT_NODES,
    seconds: float = 1.0,
    artlib: bool = True,
    install: bool = True,
    seed: int = 0,
    configs: tuple[str, ...] = tuple(CONFIGS),
    reference: bool = False,
) -> list[dict]:
    """Per-call times of the field (and of the limit pass, the numpy reference and artlib); one row per
    configuration and node count.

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
        artlib: also measure artlib's TD_FALCON in the generic configuration (imported, and installed if
            `install`, on demand).
        install: allow `pip install artlib==0.1.12` when artlib is missing.
        seed: seed of the random nodes and inputs.
        configs: names of CONFIGS to measure.
        reference: also time the numpy reference implementation.

    Row keys: config, nodes, build_s, predict_us, learn_us, limit_us, predict_limit and learn_limit (ratios to
    the limit), nodes_after_learn; reference_predict_us, reference_learn_us, predict_speedup, learn_speedup
    (None without `reference`); artlib_ + build_s, predict_us, learn_us, nodes_after_learn, and artlib_version,
    artlib_skipped (None, or why the artlib values are None); predict_ratio and learn_ratio (artlib time /
    falconet time). Progress goes to stderr.
    """
    counts = tuple(node_counts)
    if not counts or any(isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1 for n in counts):
        raise ValueError(f"node_counts must be positive ints, got {node_counts!r}")
    if not seconds > 0:
        raise ValueError(f"seconds must be > 0, got {seconds!r}")
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown or not configs:
        raise ValueError(f"configs must be some of {', '.join(CONFIGS)}; got {configs!r}")
    pairs = N_ACTIONS * int(np.prod(_HERDING_CODES))
    if any(c in HERDING_PAIRS for c in configs) and max(counts) > pairs:
        raise ValueError(f"the herding configuration has {pairs:,} distinct (state, action) pairs, not {max(counts):,}")
    art: ModuleType | None = None
    skipped: str | None = "disabled (artlib=False, --no-artlib)"
    if artlib and "generic" in configs:
        art, skipped = _import_artlib(install)
        if skipped is not None:
            _log(f"artlib rows skipped: {skipped}")
    version = None if art is None else getattr(art, "__version__", "unknown")
    if version not in (None, ARTLIB_REQUIREMENT.split("==")[1]):
        _log(f"warning: measuring artlib {version}, not {ARTLIB_REQUIREMENT}")
    rows = []
    for name in configs:
        for n in counts:
            rng = np.random.default_rng((seed, list(CONFIGS).index(name), int(n)))
            nodes = _random_nodes(name, int(n), rng)
            row: dict[str, Any] = {
                "config": name,
                "nodes": int(n),
                **_bench_field(name, nodes, seconds, rng, reference),
            }
            if name != "generic":
                row.update(_skipped_artlib("only the generic configuration is compared with artlib"))
            elif art is None:
                row.update(_skipped_artlib(skipped))
            elif n > ARTLIB_MAX_NODES:
                row.update(_skipped_artlib(f"more than {ARTLIB_MAX_NODES:,} nodes (seconds per call)"))
            else:
                row.update(_bench_artlib(art, nodes, seconds, rng), artlib_version=version)
            for op in ("predict", "learn"):
                theirs = row[f"artlib_{op}_us"]
                row[f"{op}_ratio"] = None if theirs is None else theirs / row[f"{op}_us"]
            rows.append(row)
    return rows


def format_engine_table(rows: list[dict]) -> str:
    """The rows of bench_engine as a plain-text table, with notes and a line naming the machine."""
    header = (
        "config",
        "nodes",
        "limit us",
        "predict us",
        "/limit",
        "learn us",
        "/limit",
        "numpy predict us",
        "speedup",
        "numpy learn us",
        "speedup",
        "artlib predict us",
        "artlib learn us",
    )
    body = [
        (
            r["config"],
            f"{r['nodes']:,}",
            _fmt_us(r["limit_us"]),
            _fmt_us(r["predict_us"]),
            _fmt_ratio(r["predict_limit"]),
            _fmt_us(r["learn_us"]),
            _fmt_ratio(r["learn_limit"]),
            _fmt_us(r["reference_predict_us"]),
            _fmt_ratio(r["predict_speedup"]),
            _fmt_us(r["reference_learn_us"]),
            _fmt_ratio(r["learn_speedup"]),
            _fmt_us(r["artlib_predict_us"]),
            _fmt_us(r["artlib_learn_us"]),
        )
        for r in rows
    ]
    widths = [max(len(line[i]) for line in (header, *body)) for i in range(len(header))]
    lines = [" | ".join(cell.rjust(w) for cell, w in zip(line, widths)) for line in (header, *body)]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    lines.append(
        f"times: CPU us per call, median of up to {REPEATS} timing windows; /limit = time / limit (one compiled "
        "pass reading every weight once); speedup = numpy reference time / compiled time"
    )
    versions = sorted({r["artlib_version"] for r in rows if r["artlib_version"]})
    if versions:
        lines.append(f"artlib {', '.join(versions)} (TD_FALCON over FuzzyART modules)")
    reasons: dict[str, list[str]] = {}
    for r in rows:
        if r["artlib_skipped"] and r["config"] == "generic":
            reasons.setdefault(r["artlib_skipped"], []).append(f"{r['nodes']:,}")
    for reason, nodes in reasons.items():
        lines.append(f"artlib skipped at {', '.join(nodes)} nodes: {reason}")
    m = machine_info()
    lines.append(
        f"machine: {m['platform']}; CPU {m['cpu']}, {m['cores']} logical cores; load {m['load']}; "
        f"numpy {m['numpy']}; numba {m['numba']}; Python {m['python']}; kernels {m['kernels']}"
    )
    return "\n".join(lines)


def engine_main(argv: list[str] | None = None) -> int:
    """`falconet bench engine`: run bench_engine, print the table to stdout (progress to stderr)."""
    parser = argparse.ArgumentParser(
        prog="falconet bench engine",
        description="Per-call times of the field's predict and learn against a one-pass limit, the numpy "
        "reference and artlib's TD_FALCON, at equal node counts.",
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
        "--configs",
        nargs="+",
        choices=list(CONFIGS),
        default=list(CONFIGS),
        help="configurations to measure (default: all)",
    )
    parser.add_argument(
        "--seconds",
        type=_positive_float,
        default=1.0,
        help="time budget per measurement, in seconds (default: %(default)s)",
    )
    parser.add_argument("--reference", action="store_true", help="also time the numpy reference implementation")
    parser.add_argument("--no-artlib", action="store_true", help="do not measure artlib")
    parser.add_argument("--no-install", action="store_true", help="do not pip-install artlib when it is missing")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random nodes (default: %(default)s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="also write the rows to FILE as JSON")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    rows = bench_engine(
        tuple(args.nodes),
        args.seconds,
        artlib=not args.no_artlib,
        install=not args.no_install,
        seed=args.seed,
        configs=tuple(args.configs),
        reference=args.reference,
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
    """Platform, CPU model (from /proc/cpuinfo when present), logical cores, load average, library versions, and
    whether the field kernels are the ahead-of-time module or numba JIT."""
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    try:
        load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        load = "unknown"
    return {
        "platform": platform.platform(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "load": load,
        "numpy": np.__version__,
        "numba": numba.__version__,
        "python": platform.python_version(),
        "kernels": aot.mode().name,  # ahead-of-time module or numba JIT (policy_store/aot.py)
    }


# ---------------------------------------------------------------------------------------------------- the field


def _random_nodes(config: str, n: int, rng: np.random.Generator) -> Nodes:
    """n random nodes of a configuration; in the HERDING_PAIRS ones distinct (state, action) pairs."""
    if config in HERDING_PAIRS:
        pick = rng.choice(N_ACTIONS * int(np.prod(_HERDING_CODES)), size=n, replace=False)
        codes, actions = np.unravel_index(pick, (*_HERDING_CODES, N_ACTIONS))[:4], pick % N_ACTIONS
        return Nodes(_herding_state(np.stack(codes, axis=1)), actions, rng.random(n))
    return Nodes(CONFIGS[config].states(rng, n), rng.integers(N_ACTIONS, size=n), rng.random(n))


def field_holding(cls: type[CognitiveField], params: FieldParams, nodes: Nodes) -> CognitiveField:
    """A field of class `cls` whose committed nodes are exactly `nodes` (w_R = (q, 1 - q)), loaded through a
    snapshot."""
    n, dim = nodes.states.shape
    body = {
        "state_dim": dim,
        "n_actions": N_ACTIONS,
        "n_nodes": n,
        "params": params.to_dict(),
        "dtype": "<f8",
        "w_state": np.ascontiguousarray(nodes.states, "<f8").tobytes(),
        "w_action": np.ascontiguousarray(np.eye(N_ACTIONS)[nodes.actions], "<f8").tobytes(),
        "w_reward": np.ascontiguousarray(np.stack([nodes.values, 1.0 - nodes.values], axis=1), "<f8").tobytes(),
    }
    return cls.from_bytes(seal(SNAPSHOT_FORMAT, SNAPSHOT_VERSION, body))


def _bench_field(name: str, nodes: Nodes, seconds: float, rng: np.random.Generator, reference: bool) -> dict:
    """Time predict, learn and the limit pass on a field holding `nodes` (and on the numpy reference)."""
    config = CONFIGS[name]
    n = len(nodes.values)
    t0 = time.perf_counter()
    field = field_holding(CognitiveField, config.params, nodes)
    build_s = time.perf_counter() - t0
    states = config.states(rng, POOL)
    picks = rng.integers(n, size=POOL)
    learns = [
        (nodes.states[i], int(nodes.actions[i]), float(q)) for i, q in zip(picks, _jittered(nodes.values[picks], rng))
    ]
    predict_us, learn_us = _time_ops(field, states, learns, seconds)
    limit_pass = numba.njit(cache=True)(kernels.read_all.py_func).compile(kernels.READ_ALL_SIGNATURE)  # either mode
    limit_us = _per_call_us(limit_pass, [(field._w, config.state_dim, N_ACTIONS, n)], seconds)
    row: dict[str, Any] = {
        "build_s": build_s,
        "predict_us": predict_us,
        "learn_us": learn_us,
        "limit_us": limit_us,
        "predict_limit": predict_us / limit_us,
        "learn_limit": learn_us / limit_us,
        "nodes_after_learn": field.n_nodes,
        "reference_predict_us": None,
        "reference_learn_us": None,
        "predict_speedup": None,
        "learn_speedup": None,
    }
    line = f"{name} N={n:,}: limit {limit_us:.2f} us, predict {predict_us:.2f} us, learn {learn_us:.2f} us"
    if reference:
        ref = field_holding(NumpyField, config.params, nodes)
        ref_predict, ref_learn = _time_ops(ref, states, learns, seconds)
        row.update(
            reference_predict_us=ref_predict,
            reference_learn_us=ref_learn,
            predict_speedup=ref_predict / predict_us,
            learn_speedup=ref_learn / learn_us,
        )
        line += f"; numpy predict {ref_predict:.2f} us, learn {ref_learn:.2f} us"
    _log(line)
    return row


def _time_ops(
    field: CognitiveField, states: np.ndarray, learns: list[tuple[np.ndarray, int, float]], seconds: float
) -> tuple[float, float]:
    """(predict us, learn us) per call on `field`. The states are split into rows beforehand, so that a timed
    call does not also make a view of the pool; the calls go to the bound methods directly."""
    return _per_call_us(field.predict, [(x,) for x in states], seconds), _per_call_us(field.learn, learns, seconds)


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
    states = fusion.modules[0].prepare_data(_uniform_states(rng, POOL))
    action_space = np.eye(N_ACTIONS)

    predicts = [(x, action_space) for x in states]
    falcon.get_actions_and_rewards(*predicts[0])  # first calls outside the timing (numba compiles on first use)
    falcon.partial_fit(*learn_args[0])
    predict_us = _per_call_us(falcon.get_actions_and_rewards, predicts, seconds)
    learn_us = _per_call_us(falcon.partial_fit, learn_args, seconds)
    _log(f"generic N={n:,} artlib: build {build_s:.2f} s, predict {predict_us:,.1f} us, learn {learn_us:,.1f} us")
    return {
        "artlib_build_s": build_s,
        "artlib_predict_us": predict_us,
        "artlib_learn_us": learn_us,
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
    keys = ("build_s", "predict_us", "learn_us", "nodes_after_learn")
    return {**{f"artlib_{k}": None for k in keys}, "artlib_version": None, "artlib_skipped": reason}


# ---------------------------------------------------------------------------------------------------- helpers


def _per_call_us(op: Callable[..., Any], inputs: list[tuple[Any, ...]], seconds: float) -> float:
    """Median CPU microseconds per call op(*args), args cycling through `inputs`, over the timing windows (see
    the module doc). The loop around the calls costs about 20 ns per call (an iterator step and the argument
    unpacking), which the times include."""
    clock = time.process_time
    feed = itertools.cycle(inputs)

    def run(count: int) -> None:
        for args in itertools.islice(feed, count):
            op(*args)

    batch = 1
    while True:  # calibrate: a batch that takes at least a millisecond (this also warms the caches)
        t0 = clock()
        run(batch)
        if clock() - t0 >= 1e-3 or batch >= 1 << 20:
            break
        batch *= 2
    window = seconds / REPEATS
    times: list[float] = []
    start = clock()
    while len(times) < REPEATS and (not times or clock() - start < seconds):
        calls, t0 = 0, clock()
        while True:
            run(batch)
            calls += batch
            elapsed = clock() - t0
            if elapsed >= window:
                break
        times.append(elapsed / calls * 1e6)
    return statistics.median(times)


def _jittered(q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """q +- LEARN_Q_JITTER (uniform), clipped to [0, 1]."""
    return np.clip(q + rng.uniform(-LEARN_Q_JITTER, LEARN_Q_JITTER, q.shape), 0.0, 1.0)


def _fmt_us(us: float | None) -> str:
    if us is None:
        return "-"
    return f"{us:,.0f}" if us >= 100 else f"{us:.2f}" if us < 10 else f"{us:.1f}"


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
