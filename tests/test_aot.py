"""The ahead-of-time kernels (policy_store/aot.py): the same bits as numba's JIT, no numba in an agent process,
and numba JIT with a named reason when the module is missing or broken.

Each check runs in a child process, since a process resolves its kernels once; the module itself is built (or
found) once per session by `aot.ensure_built`, as the launcher and `falconet build-kernels` do."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from policy_store import aot

ROOT = Path(__file__).resolve().parent.parent

# A random stream through every entry point, printed as one digest per kind of operation: predict and
# predict_many on a generalising (minefield) and an indexed (herding, state vigilance 1) field, learn, direct
# access, snapshot rebuild (refresh_all) and set_nodes (write_nodes), the exact index's key relations, and the
# learner's greedy choice on Q values with ties.
STREAM = r"""
import hashlib, json, sys
import numpy as np
from agent_node.learner import TDFalconLearner
from launch.config import DOMAIN_PARAMS
from policy_store import aot
from policy_store.field import CognitiveField
from policy_store.params import FieldParams

digests = {}
def put(kind, value):
    digests.setdefault(kind, hashlib.sha256()).update(np.asarray(value, np.float64).tobytes())

for domain, s, a in (("minefield", 18, 5), ("herding", 24, 9)):
    params = FieldParams().replace(**DOMAIN_PARAMS[domain])
    field = CognitiveField(s, a, params)
    rng = np.random.default_rng(7)
    states = rng.choice(np.linspace(0.0, 1.0, 4), size=(150, s))  # repeated inputs: index hits and covering keys
    for i in range(1200):
        x = states[rng.integers(len(states))]
        put(domain + " learn", field.learn(x, int(rng.integers(a)), float(rng.random())))
        if i % 5 == 0:
            put(domain + " predict", field.predict(states[rng.integers(len(states))]))
            put(domain + " predict", field.predict(rng.random(s)))
            put(domain + " direct", [-1 if (d := field.direct_access(x)) is None else d])
    put(domain + " predict_many", field.predict_many(states[:40]))
    copy = CognitiveField.from_bytes(field.to_bytes())
    copy.set_nodes([3, copy.n_nodes], [field.node_weights(5), field.node_weights(9)])
    put(domain + " rebuilt", copy.predict_many(states[:40]))
    put(domain + " rebuilt", [copy.learn(x, 1, 0.5) for x in states[40:80]])
    put(domain + " templates", np.concatenate([t.ravel() for t in copy.templates()]))

    learner = TDFalconLearner(field, a, params, np.random.default_rng(3))
    for trial in range(60):
        mask = rng.random(a) < 0.7
        mask[rng.integers(a)] = True
        put("greedy", [learner.start(states[rng.integers(len(states))], mask)])
        for _ in range(10):
            q_tied = np.round(rng.random(a) * 3) / 3  # few distinct values: ties broken at random
            put("greedy", learner._choose(q_tied, mask))
            put("greedy", [learner.step(0.1, states[rng.integers(len(states))], mask)])
        learner.finish(float(trial % 2))
print(json.dumps({"mode": aot.mode().name, "digests": {k: v.hexdigest() for k, v in sorted(digests.items())}}))
"""

# What an agent process imports and runs (a replica field rebuilt from a snapshot, its deltas, predicts and
# the learner), then which modules and mappings the process holds.
AGENT = r"""
import json, sys
import numpy as np
import agent_node.node
from agent_node.learner import TDFalconLearner
from launch.config import DOMAIN_PARAMS
from policy_store import aot, kernels
from policy_store.field import CognitiveField
from policy_store.params import FieldParams

kernels.compiled()
params = FieldParams().replace(**DOMAIN_PARAMS["herding"])
source = CognitiveField(24, 9, params)
rng = np.random.default_rng(0)
for _ in range(50):
    source.learn(rng.random(24), int(rng.integers(9)), 0.5)
field = CognitiveField.from_bytes(source.to_bytes())
field.set_nodes([field.n_nodes], [source.node_weights(0)])
learner = TDFalconLearner(field, 9, params, rng)
learner.start(rng.random(24))
for _ in range(20):
    learner.step(0.0, rng.random(24))
learner.finish(1.0)
maps = open("/proc/self/maps").read()
print(json.dumps({
    "mode": aot.mode().name,
    "reason": aot.mode().reason,
    "modules": sorted(m for m in sys.modules if m.split(".")[0] in ("numba", "llvmlite")),
    "llvm_mapped": "llvmlite" in maps or "libLLVM" in maps,
}))
"""


# In-process trials of every domain's world (each shepherd sensing mode, the traffic world, the minefield), the
# worlds' kernels called directly (seeding and draws, every sensing function), then one digest per domain and
# which modules the process holds: the worlds' kernels (world_server/rng.py, sensing.py, minefield.py) come from
# the same ahead-of-time module as the field's.
WORLDS = r"""
import hashlib, json, sys
import numpy as np
from launch.config import RunConfig
from launch.inprocess import build_team, play_trial
from policy_store import aot
from world_server import rng, sensing
from world_server.domains import make, trial_seed

digests = {}
def put(kind, value):
    digests.setdefault(kind, hashlib.sha256()).update(np.asarray(value, np.float64).tobytes())

for domain, options in (("minefield", {}), ("herding", {"sensing": "nam"}), ("herding", {"sensing": "cat"}),
                        ("herding", {"sensing": "joint"}), ("traffic", {"domain_options": {"vehicles": 4}})):
    config = RunConfig(domain, trials=8, **options)
    env = make(config.domain, **config.world_options)
    team = build_team(config, env, 0)
    for trial in range(1, 9):
        put(domain, play_trial(env, team, trial_seed(0, trial)))
    put(domain, [field.n_nodes for field in team.fields.values()])
st = rng.new_state()
for seed in (0, 5, 2**32 - 1):
    rng.seed_state(st, seed)
    out = np.empty(12, np.int64)
    rng.sample(st, 256, out)
    put("rng", [*out, rng.below(st, 7), rng.next_uint64(st) >> 12, rng.sequence_word(seed, 3)])
    put("rng", rng.seed_sequence_words(np.array([seed, 1], np.uint64), 9))
r = np.random.default_rng(1)
for n in (1, 2, 5):
    team = tuple((int(x), int(y)) for x, y in r.integers(0, 9, (n, 2)))
    targets = tuple((int(x), int(y)) for x, y in r.integers(0, 9, (n, 2)))
    put("sensing", sensing.team_states(team, targets, 2.0, 0.01, extra=r.random((3, 2)), rows=(1,) * n))
    put("sensing", [sensing.cat_state(i, team, targets[i]) for i in range(n)])
    put("sensing", sensing.joint_states(team, targets))
    put("sensing", sensing.nearest_cells(team, targets))
print(json.dumps({
    "mode": aot.mode().name,
    "modules": sorted(m for m in sys.modules if m.split(".")[0] in ("numba", "llvmlite")),
    "digests": {k: v.hexdigest() for k, v in sorted(digests.items())},
}))
"""


@pytest.fixture(scope="session")
def aot_module() -> Path:
    """The AOT module for the current sources, built once if missing (skips where it cannot be built)."""
    path, reason = aot.ensure_built()
    if path is None:
        pytest.skip(reason)
    return path


def _run(script: str, **env: str) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", script],
        cwd=ROOT,
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1])


@pytest.mark.integration
def test_aot_entry_points_give_the_jit_bits(aot_module: Path) -> None:
    jit = _run(STREAM, FALCONET_KERNELS="jit")
    compiled = _run(STREAM, FALCONET_KERNELS="auto")
    assert (jit["mode"], compiled["mode"]) == ("jit", "aot")
    assert len(jit["digests"]) == 13
    assert compiled["digests"] == jit["digests"]


@pytest.mark.integration
def test_an_agent_process_loads_no_numba(aot_module: Path) -> None:
    info = _run(AGENT, FALCONET_KERNELS="auto")
    assert info["mode"] == "aot", info["reason"]
    assert info["modules"] == []
    assert not info["llvm_mapped"]


@pytest.mark.integration
def test_the_worlds_run_on_the_module_without_numba_and_give_the_jit_bits(aot_module: Path) -> None:
    jit = _run(WORLDS, FALCONET_KERNELS="jit")
    compiled = _run(WORLDS, FALCONET_KERNELS="auto")
    assert (jit["mode"], compiled["mode"]) == ("jit", "aot")
    assert compiled["modules"] == [] and "numba" in jit["modules"]
    assert len(jit["digests"]) == 5
    assert compiled["digests"] == jit["digests"]


@pytest.mark.integration
def test_without_the_module_the_kernels_are_jit_and_say_why(tmp_path: Path) -> None:
    missing = _run(AGENT, FALCONET_KERNEL_DIR=str(tmp_path))
    assert missing["mode"] == "jit"
    assert "no ahead-of-time module" in missing["reason"] and str(tmp_path) in missing["reason"]
    assert "numba" in missing["modules"]

    env = {**os.environ, aot.ENV_DIR: str(tmp_path)}
    names = subprocess.run(
        [sys.executable, "-c", "from policy_store import aot; print(aot.failure_path()); "
         "print(aot.module_path()); print(aot.module_path(aot.EXTENSION_NO_REFCOUNT))"],
        cwd=ROOT, env=env, capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    failure, modules = Path(names[0]), [Path(name) for name in names[1:]]
    for path in modules:
        path.write_bytes(b"not a shared object")
    broken = _run(AGENT, FALCONET_KERNEL_DIR=str(tmp_path))
    assert broken["mode"] == "jit" and "does not load" in broken["reason"] and str(modules[0]) in broken["reason"]

    modules[0].unlink()  # one module of the two is not a module
    half = _run(AGENT, FALCONET_KERNEL_DIR=str(tmp_path))
    assert half["mode"] == "jit" and "no ahead-of-time module" in half["reason"] and str(modules[0]) in half["reason"]

    modules[1].unlink()
    failure.write_text("error: command 'gcc' failed: No such file or directory\n")
    failed = _run(AGENT, FALCONET_KERNEL_DIR=str(tmp_path))
    assert failed["mode"] == "jit" and "command 'gcc' failed" in failed["reason"]
    again = subprocess.run(  # a failed build is reported, not retried, by the launcher's ensure_built
        [sys.executable, "-c", "from policy_store import aot; print(aot.ensure_built())"],
        cwd=ROOT, env=env, capture_output=True, text=True, check=True, timeout=30,
    ).stdout  # fmt: skip
    assert "(None, " in again and "command 'gcc' failed" in again


def test_a_bad_mode_setting_is_named(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", "import policy_store.kernels"],
        cwd=ROOT,
        env={**os.environ, aot.ENV_MODE: "fast"},
        capture_output=True,
        text=True,
    )
    assert proc.returncode != 0 and "FALCONET_KERNELS must be 'auto' or 'jit', got 'fast'" in proc.stderr
