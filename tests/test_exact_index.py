"""Tests of the exact-state index (policy_store/exact_index.py) that searches with state vigilance 1 use.

Every check compares three fields fed the same operations: the indexed CognitiveField, the same field made to
scan (its index never answers, so every search looks at all covering nodes), and the numpy reference
(policy_store/field_reference.py). States are drawn from a small grid on purpose, so that many inputs repeat
(the index answers) and many templates cover others without being equal (a covering key's nodes must be
candidates too); some ties are built by hand.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import field_from_nodes

from policy_store import CognitiveField, FieldParams
from policy_store.field_reference import NumpyField

STATE_DIM, N_ACTIONS = 8, 4
HERDING_LIKE = FieldParams(
    rho=(1.0, 1.0, 1.0),
    rho_predict=(1.0, 1.0, 0.0),
    alpha=(0.5, 0.5, 0.5),
    readout="midpoint",
    direct_rho=(1.0, 0.1, 0.5),
)


def _scanning(field: CognitiveField) -> CognitiveField:
    """Make `field` ignore its index when searching (it still keeps the index up to date)."""
    field._candidates = lambda xs: None  # type: ignore[method-assign]
    return field


def _state(rng: np.random.Generator) -> np.ndarray:
    """A state of a distance pair (1/(1 + d), 1 - 1/(1 + d)), a one-hot bearing of 4 that may be all zeros, and
    two graded entries that make some states cover others."""
    x = np.zeros(STATE_DIM)
    x[0] = 1.0 / (1.0 + rng.integers(0, 3))
    x[1] = 1.0 - x[0]
    if rng.random() < 0.8:
        x[2 + rng.integers(0, 4)] = 1.0
    x[6] = rng.choice([0.0, 0.25, 0.5, 1.0])
    x[7] = rng.choice([0.0, 1.0 / 3.0, 1.0])
    return x


def _fields(params: FieldParams) -> tuple[CognitiveField, CognitiveField, NumpyField]:
    return (
        CognitiveField(STATE_DIM, N_ACTIONS, params, capacity=2),
        _scanning(CognitiveField(STATE_DIM, N_ACTIONS, params, capacity=2)),
        NumpyField(STATE_DIM, N_ACTIONS, params, capacity=2),
    )


def _same(fields, x: np.ndarray, context: str) -> None:
    """Same predictions and direct accesses from every field for state x."""
    want = fields[-1].predict(x)
    for f in fields[:-1]:
        np.testing.assert_array_equal(f.predict(x), want, err_msg=context)
    assert len({f.direct_access(x) for f in fields}) == 1, context


def _same_templates(fields, context: str) -> None:
    ref = fields[-1]
    for f in fields[:-1]:
        assert f.n_nodes == ref.n_nodes, context
        for got, want in zip(f.templates(), ref.templates()):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12, err_msg=context)


@pytest.mark.parametrize("overwrite", ["state", "state_action"])
@pytest.mark.parametrize("beta", [1.0, 0.5])
def test_indexed_field_equals_scan_and_numpy_over_a_long_random_run(overwrite, beta):
    """4,000 random learns, predicts and direct accesses per overwrite mode and learning rate: the indexed
    field, the scanning field and the numpy reference return the same winners, values and templates; the run
    creates keys that cover other keys, and a field restored from a snapshot along the way (its index
    rebuilt) goes on exactly like the original."""
    params = HERDING_LIKE.replace(overwrite=overwrite, beta=beta)
    fields = _fields(params)
    rng = np.random.default_rng(11)
    covered = 0
    for step in range(4000):
        x = _state(rng)
        if rng.random() < 0.6:
            a, q = int(rng.integers(N_ACTIONS)), float(rng.choice([0.0, 0.5, 1.0, rng.random()]))
            assert len({f.learn(x, a, q) for f in fields}) == 1, f"step {step}"
        else:
            _same(fields, x, f"step {step}")
        if step % 1000 == 999:
            _same_templates(fields, f"step {step}")
            restored = CognitiveField.from_bytes(fields[0].to_bytes())
            assert restored.to_bytes() == fields[0].to_bytes()
            fields = (restored, *fields[1:])
            assert restored._index is not None
            covered = max(covered, sum(len(above) for above in restored._index._above))
    _same_templates(fields, "end")
    assert fields[0].n_nodes > 150
    assert covered > 0  # some keys are covered by others: the index had to add their nodes


@pytest.mark.parametrize("overwrite", ["state", "state_action"])
def test_tie_between_an_exact_and_a_covering_template_goes_to_the_lower_index(overwrite):
    """Node 0's template differs from the input but covers it with exactly the same overlap and norm in
    floating point (the 1e-17 entries vanish in the sums), so nodes 0 and 1 tie on the choice: every path takes
    node 0, which is not under the input's key, as the scanning field and the numpy reference do."""
    params = HERDING_LIKE.replace(overwrite=overwrite)
    x = np.array([1.0, 1e-17, 0.0, 0.0])
    ws = [[1.0, 2e-17, 0.0, 0.0], x, [0.0, 0.0, 1.0, 0.0]]
    wa = [[1, 0], [1, 0], [1, 0]]
    wr = [[0.75, 0.25], [0.25, 0.75], [0.5, 0.5]]
    fields = tuple(field_from_nodes(params, ws, wa, wr, cls) for cls in (CognitiveField, CognitiveField, NumpyField))
    _scanning(fields[1])
    index = fields[0]._index
    assert index is not None and index._above[index._slot_of[x.tobytes()]]  # node 0's key covers x's
    _same(fields, x, "tie")
    assert fields[0].predict(x)[0] == 0.75  # node 0's midpoint value
    assert {f.learn(x, 0, 0.5) for f in fields} == {0}
    _same_templates(fields, "after learn")


def test_input_no_node_holds_scans_and_then_is_indexed():
    """An input that is no node's template is searched by the scan (the index has no key for it); once a node
    holds it, the index answers with that node and every node whose template covers it."""
    params = HERDING_LIKE.replace(overwrite="state_action")
    f = CognitiveField(4, 2, params)
    wide, narrow = np.array([1.0, 1.0, 0.5, 0.0]), np.array([1.0, 0.5, 0.5, 0.0])
    assert f.learn(wide, 0, 0.75) == 0
    assert f._candidates(narrow) is None
    assert f.learn(narrow, 1, 0.25) == 1  # action 1: node 0 (action 0) cannot take it
    np.testing.assert_array_equal(f._candidates(narrow), [0, 1])
    np.testing.assert_array_equal(f._candidates(wide), [0])
    # node 0 covers narrow and holds action 0: it wins, fails the reward match and is overwritten with narrow
    assert f.learn(narrow, 0, 0.5) == 0
    np.testing.assert_array_equal(f._candidates(narrow), [0, 1])
    np.testing.assert_array_equal(f.templates()[0][0], narrow)
    assert f._candidates(wide) is None  # no node holds wide any more


def test_fields_without_state_vigilance_one_keep_no_index():
    """Only a field with some search at state vigilance 1 keeps an index."""
    assert CognitiveField(4, 2, FieldParams())._index is None
    assert CognitiveField(4, 2, FieldParams(rho=(1.0, 0.2, 0.5)))._index is not None
