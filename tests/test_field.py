"""Tests of CognitiveField (policy_store/field.py) against the TD-FALCON field dynamics of docs/model.md.

Four groups:
  * hand-computed cases of each equation (choice, match, reset + match tracking, perfect-state-match
    overwrite, learning, commitment, readouts, direct code access);
  * properties over random inputs, checked against ``reference_search`` / ``reference_predict``: plain Python
    loops over the nodes that implement docs/model.md, section 1, literally;
  * snapshot round trip and corruption, and input / parameter validation;
  * the compiled kernels against the numpy reference (policy_store/field_reference.py): random streams, long
    runs per overwrite mode and vigilance setting, and choice ties built on purpose.

Hand-computed cases use dyadic numbers (multiples of 1/8) wherever a match value is compared with a vigilance,
so the boundary cases are exact in floating point. Only the public API plus ``templates()``,
``node_values()`` and ``n_nodes`` is used (one test reads the cached per-node sums).
"""

from __future__ import annotations

import hashlib
from typing import Any

import msgpack
import numpy as np
import pytest
from helpers import field_from_nodes

from policy_store import CognitiveField, FieldParams, SnapshotError
from policy_store.field_reference import NumpyField

# ---------------------------------------------------------------------------------------------------------------
# Reference model: the field dynamics (docs/model.md, section 1) as plain Python loops
# ---------------------------------------------------------------------------------------------------------------


def _norm(v) -> float:
    """|v|: the L1 norm (sum of entries) of a non-negative vector."""
    return float(np.sum(v))


def _and(x, w) -> np.ndarray:
    """Fuzzy AND: element-wise minimum."""
    return np.minimum(np.asarray(x, float), np.asarray(w, float))


def _nodes_with_uncommitted(templates, state_dim: int, n_actions: int) -> list[tuple[np.ndarray, ...]]:
    """Committed nodes (from templates()) followed by the uncommitted node (all ones) at index n_nodes."""
    ws, wa, wr = templates
    nodes: list[tuple[np.ndarray, ...]] = [(ws[j], wa[j], wr[j]) for j in range(len(ws))]
    nodes.append((np.ones(state_dim), np.ones(n_actions), np.ones(2)))
    return nodes


def reference_search(templates, x, alpha, gamma, rho, psi, overwrite: str = "state") -> tuple[int, bool]:
    """Resonance search with match tracking, one Python iteration per visited node.

    templates: (w_S, w_A, w_R) of the committed nodes, as returned by CognitiveField.templates().
    x: the input (x_S, x_A, x_R). Returns (J, perfect_mismatch): the node where the search ends and whether it
    ended because a failing winner had state match exactly 1 (and, with overwrite 'state_action', action match 1).
    """
    x = tuple(np.asarray(v, float) for v in x)
    nodes = _nodes_with_uncommitted(templates, len(x[0]), len(x[1]))
    # Choice: T_j = sum_k gamma_k |x_k ^ w_j^k| / (alpha_k + |w_j^k|)
    choice = []
    for node in nodes:
        t = 0.0
        for k in range(3):
            t += gamma[k] * _norm(_and(x[k], node[k])) / (alpha[k] + _norm(node[k]))
        choice.append(t)

    def match(k: int, w) -> float:
        # m^k = |x_k ^ w^k| / |x_k|, and 1 when x_k is all zeros
        size = _norm(x[k])
        return _norm(_and(x[k], w)) / size if size > 0 else 1.0

    rho_s = rho[0]
    remaining = list(range(len(nodes)))  # ascending index, so a strict '>' keeps the first on ties
    while remaining:
        J = remaining[0]
        for j in remaining:
            if choice[j] > choice[J]:
                J = j
        m = [match(k, nodes[J][k]) for k in range(3)]
        if m[0] >= rho_s and m[1] >= rho[1] and m[2] >= rho[2]:
            return J, False  # resonance
        remaining.remove(J)  # reset
        if m[0] == 1.0 and (overwrite == "state" or m[1] == 1.0):
            return J, True  # perfect state match: stop (and overwrite when learning)
        if m[0] > rho_s:
            rho_s = min(m[0] + psi, 1.0)  # match tracking on the state channel only
    raise AssertionError("the uncommitted node always resonates; the search cannot run out of nodes")


def reference_learn(templates, xs, action: int, q: float, params: FieldParams):
    """Expected (J, kind, new templates) of CognitiveField.learn under the rules of docs/model.md, section 1.7.

    kind is 'overwrite', 'commit' or 'resonance'.
    """
    ws, wa, wr = (np.array(t, float) for t in templates)
    xs = np.asarray(xs, float)
    xa = np.eye(wa.shape[1])[action]
    xr = np.array([q, 1.0 - q])
    J, perfect = reference_search(
        (ws, wa, wr), (xs, xa, xr), params.alpha, params.gamma, params.rho, params.psi, params.overwrite
    )
    n = len(ws)
    if perfect:
        ws[J], wa[J], wr[J] = xs, xa, xr
        kind = "overwrite"
    elif J == n:
        ws, wa, wr = np.vstack([ws, xs]), np.vstack([wa, xa]), np.vstack([wr, xr])
        kind = "commit"
    else:
        b = params.beta
        ws[J] = (1 - b) * ws[J] + b * np.minimum(xs, ws[J])
        wa[J] = (1 - b) * wa[J] + b * np.minimum(xa, wa[J])
        # value_learning 'widen': the value box grows to cover q; 'move': the value moves to q
        wr[J] = (1 - b) * wr[J] + b * (xr if params.value_learning == "move" else np.minimum(xr, wr[J]))
        kind = "resonance"
    return J, kind, (ws, wa, wr)


def _readout(w_r, params: FieldParams) -> float:
    """Value of a committed node: 'lower' = w_R[0], 'midpoint' = (w_R[0] + 1 - w_R[1]) / 2."""
    return float(w_r[0]) if params.readout == "lower" else float((w_r[0] + 1.0 - w_r[1]) / 2.0)


def reference_predict(field: CognitiveField, state) -> np.ndarray:
    """Q(state, a) for every action by a plain loop (docs/model.md, section 1.9).

    With zero prediction vigilance: for each action a, argmax over all nodes (uncommitted included, first index
    on ties) of gamma_S |x ^ w_S| / (alpha_S + |w_S|) + gamma_A w_A[a] / (alpha_A + |w_A|); read the winner's value
    (initial_q for the uncommitted node). With non-zero prediction vigilance: the full reference search with
    A = one-hot a, R = (1, 1), gamma_R = 0 and rho = rho_predict, reading the node where the search ends.
    """
    p = field.params
    tpl = field.templates()
    n = field.n_nodes
    xs = np.asarray(state, float)
    nodes = _nodes_with_uncommitted(tpl, field.state_dim, field.n_actions)
    out = np.empty(field.n_actions)
    for a in range(field.n_actions):
        if not any(p.rho_predict):
            best, best_t = 0, -np.inf
            for j, (w_s, w_a, _) in enumerate(nodes):
                t = p.gamma[0] * _norm(_and(xs, w_s)) / (p.alpha[0] + _norm(w_s)) + p.gamma[1] * w_a[a] / (
                    p.alpha[1] + _norm(w_a)
                )
                if t > best_t:
                    best, best_t = j, t
        else:
            x = (xs, np.eye(field.n_actions)[a], np.ones(2))
            best, _ = reference_search(
                tpl, x, p.alpha, (p.gamma[0], p.gamma[1], 0.0), p.rho_predict, p.psi, p.overwrite
            )
        out[a] = p.initial_q if best == n else _readout(tpl[2][best], p)
    return out


def reference_direct_access(field: CognitiveField, state) -> int | None:
    """Direct code access by the reference search: A = all ones, R = (1, 0), direct vigilance and alpha."""
    p = field.params
    x = (np.asarray(state, float), np.ones(field.n_actions), np.array([1.0, 0.0]))
    J, perfect = reference_search(
        field.templates(), x, (p.direct_alpha,) * 3, p.gamma, p.direct_rho, p.psi, p.overwrite
    )
    if perfect or J == field.n_nodes:
        return None
    return int(np.argmax(field.templates()[1][J]))


def _field(state_dim: int, n_actions: int, **params) -> CognitiveField:
    return CognitiveField(state_dim, n_actions, FieldParams(**params))


def _assert_templates(field: CognitiveField, ws, wa, wr) -> None:
    got = field.templates()
    np.testing.assert_array_equal(got[0], np.asarray(ws, float).reshape(got[0].shape))
    np.testing.assert_array_equal(got[1], np.asarray(wa, float).reshape(got[1].shape))
    np.testing.assert_array_equal(got[2], np.asarray(wr, float).reshape(got[2].shape))


# ---------------------------------------------------------------------------------------------------------------
# 1. Equations on hand-computed cases
# ---------------------------------------------------------------------------------------------------------------


def _two_node_field(n_actions: int = 2, **params) -> CognitiveField:
    """Node 0 = ((1/4, 3/4), a0, q 7/8); node 1 = ((3/4, 1/4), a1, q 1/4).

    Second learn, with the defaults alpha = 0.1, gamma = (1, 1, 0) and n_actions = 2:
      T_0   = |(3/4,1/4) ^ (1/4,3/4)| / (0.1 + 1) + gamma_A * 0 / 1.1 = 0.5 / 1.1          = 0.4545
      T_unc = 1 / (0.1 + 2) + gamma_A * 1 / (0.1 + n_actions)        = 0.4762 + 0.4762   = 0.9524
    so the uncommitted node wins and commits node 1 (also for gamma_A = 0.1 or n_actions = 3).
    """
    f = _field(2, n_actions, **params)
    assert f.learn([0.25, 0.75], 0, 0.875) == 0
    assert f.learn([0.75, 0.25], 1, 0.25) == 1
    assert f.n_nodes == 2
    return f


def test_choice_action_term_decides_with_default_gamma():
    """T_j = gamma_S|x^w_S|/(alpha_S+|w_S|) + gamma_A w_A[a]/(alpha_A+|w_A|): with gamma_A = 1 the action term
    makes each action pick its own node, and an action no node holds reads the uncommitted node (initial_q)."""
    f = _two_node_field(n_actions=3, initial_q=0.375)
    # probe s = (1/2, 1/2); |s ^ w_0| = 1/4 + 1/2 = 3/4, |s ^ w_1| = 1/2 + 1/4 = 3/4, |w_0| = |w_1| = 1
    # a0: T_0 = 0.75/1.1 + 1/1.1 = 1.591, T_1 = 0.75/1.1 + 0 = 0.682, T_unc = 1/2.1 + 1/3.1 = 0.799 -> node 0
    # a1: T_0 = 0.682, T_1 = 1.591, T_unc = 0.799                                         -> node 1
    # a2: T_0 = T_1 = 0.682 (w_A[2] = 0 for both), T_unc = 0.799                          -> uncommitted
    np.testing.assert_array_equal(f.predict([0.5, 0.5]), [0.875, 0.25, 0.375])


def test_choice_state_term_dominates_with_small_gamma_a():
    """With gamma_A = 0.1 the state term dominates: both actions at state (3/4, 1/4) pick node 1, although
    node 1 holds action 1 only (so Q(s, a0) is read from a node of another action); with gamma_A = 1 action 0
    picks node 0 instead."""
    f = _two_node_field(gamma=(1.0, 0.1, 0.0))
    # s = (3/4, 1/4): |s ^ w_0| = 1/4 + 1/4 = 1/2, |s ^ w_1| = 1
    # a0: T_0 = 0.5/1.1 + 0.1*1/1.1 = 0.545, T_1 = 1/1.1 + 0 = 0.909, T_unc = 1/2.1 + 0.1/2.1 = 0.524 -> node 1
    # a1: T_0 = 0.455, T_1 = 0.909 + 0.091 = 1.0, T_unc = 0.524                                      -> node 1
    np.testing.assert_array_equal(f.predict([0.75, 0.25]), [0.25, 0.25])
    g = _two_node_field()
    # gamma_A = 1, a0: T_0 = 0.5/1.1 + 1/1.1 = 1.364, T_1 = 0.909, T_unc = 0.952                      -> node 0
    np.testing.assert_array_equal(g.predict([0.75, 0.25]), [0.875, 0.25])


def test_choice_ties_go_to_the_first_index():
    """Equal choice values: predict and learn both take the lower node index."""

    def build(order):
        f = _field(2, 2)
        for s, q in order:
            f.learn(s, 0, q)
        assert f.n_nodes == 2
        return f

    a, b = ([0.25, 0.75], 0.875), ([0.75, 0.25], 0.125)
    # Second learn: T_0 = 0.5/1.1 + 1/1.1 = 1.364 > T_unc = 0.952; m_S = 1/2, m_R = 1/8 + 1/8 = 1/4 < 0.5 -> reset,
    # vigilance to 0.501, uncommitted commits node 1.
    # Probe (1/2, 1/2), a0: |s ^ w| = 3/4 for both, |w| = 1 for both -> T_0 = T_1 = 0.75/1.1 + 1/1.1 exactly.
    assert build([a, b]).predict([0.5, 0.5])[0] == 0.875
    assert build([b, a]).predict([0.5, 0.5])[0] == 0.125
    f = build([a, b])
    # learn ((1/2,1/2), a0, q 1/2): both tie; node 0: m_S = 3/4, m_R = min(.5,.875) + min(.5,.125) = 5/8 >= 0.5
    assert f.learn([0.5, 0.5], 0, 0.5) == 0
    _assert_templates(f, [[0.25, 0.5], [0.75, 0.25]], [[1, 0], [1, 0]], [[0.5, 0.125], [0.125, 0.875]])


@pytest.mark.parametrize("rho_s, expected_node", [(0.5, 0), (0.5 + 1 / 64, 1)])
def test_state_match_is_overlap_over_input_norm(rho_s, expected_node):
    """m_S = |x ^ w_S| / |x_S|: an input with m_S = 1/2 resonates at rho_S = 1/2 and commits a new node just
    above it (a failure on the state channel does not raise the vigilance)."""
    f = _field(2, 2, rho=(rho_s, 0.2, 0.5))
    f.learn([0.25, 0.75], 0, 0.875)
    # x = (3/4, 1/4): |x ^ w_0| = 1/4 + 1/4 = 1/2, |x| = 1 -> m_S = 1/2; T_0 = 1.364 > T_unc = 0.952
    assert f.learn([0.75, 0.25], 0, 0.875) == expected_node
    assert f.n_nodes == expected_node + 1


@pytest.mark.parametrize("rho_r, perfect_overwrite", [(0.5, False), (0.5 + 1 / 64, True)])
def test_reward_match_is_one_minus_value_gap(rho_r, perfect_overwrite):
    """m_R = |(q, 1-q) ^ (q0, 1-q0)| / 1 = 1 - |q - q0|: q = 3/8 against q0 = 7/8 gives m_R = 1/2, which resonates
    at rho_R = 1/2 (w_R <- x_R ^ w_R) and fails just above (then, same state: perfect-match overwrite)."""
    f = _field(2, 2, rho=(0.2, 0.2, rho_r))
    f.learn([0.25, 0.75], 0, 0.875)
    # m_R = min(3/8, 7/8) + min(5/8, 1/8) = 3/8 + 1/8 = 1/2
    assert f.learn([0.25, 0.75], 0, 0.375) == 0
    assert f.n_nodes == 1
    expected_wr = [0.375, 0.625] if perfect_overwrite else [0.375, 0.125]  # input vs x_R ^ w_R
    _assert_templates(f, [[0.25, 0.75]], [[1, 0]], [expected_wr])


@pytest.mark.parametrize("rho_a, expected_node", [(0.0, 0), (0.2, 1)])
def test_action_match_is_template_entry_of_the_action(rho_a, expected_node):
    """m_A = |e_a ^ w_A| / |e_a| = w_A[a]: a node of action 0 that wins for action 1 has m_A = 0, so it resonates
    only at rho_A = 0 (and its action template becomes e_1 ^ e_0 = 0); at rho_A = 0.2 it is reset and, its
    state match 15/16 being above rho_S, the vigilance rises and the uncommitted node commits."""
    f = _field(8, 3, rho=(0.2, rho_a, 0.5))
    w = [0.5] * 8  # four features at 1/2, complement-coded
    x = [0.75, 0.5, 0.5, 0.5, 0.25, 0.5, 0.5, 0.5]  # first feature 3/4
    f.learn(w, 0, 0.875)
    # |x ^ w| = 7 * 1/2 + 1/4 = 3.75, |x| = |w| = 4 -> m_S = 15/16
    # T_0 = 3.75 / 4.1 + 0 = 0.915 > T_unc = 4/8.1 + 1/3.1 = 0.494 + 0.323 = 0.816
    assert f.learn(x, 1, 0.875) == expected_node
    if expected_node == 0:
        _assert_templates(f, [[0.5, 0.5, 0.5, 0.5, 0.25, 0.5, 0.5, 0.5]], [[0, 0, 0]], [[0.875, 0.125]])
    else:
        assert f.n_nodes == 2


def test_zero_state_has_match_one():
    """m_k = 1 when x_k is all zeros: an all-zero state against a node that fails on reward is a perfect state
    match, so the node is overwritten instead of a new node being committed."""
    f = _field(2, 2)
    f.learn([0.25, 0.75], 0, 0.875)
    # T_0 = 0/1.1 + 1/1.1 = 0.909 > T_unc = 0/2.1 + 1/2.1 = 0.476; m_S = 1, m_R = 1/8 + 1/8 = 1/4 < 0.5
    assert f.learn([0.0, 0.0], 0, 0.125) == 0
    _assert_templates(f, [[0, 0]], [[1, 0]], [[0.125, 0.875]])


def _tracking_field(**params) -> CognitiveField:
    """Three nodes of action 0 over a 4-dim state (alpha = 0.1, rho = (0.2, 0.2, 0.5)):

    node 0 = B = (1/2, 1/2, 0, 0), q 7/8;  node 1 = A = (1, 1/2, 0, 0), q 1/8;  node 2 = C = (1, 3/4, 1, 0), q 7/8.
    Building it already needs match tracking:
      learn A: T_B = 1/1.1 + 1/1.1 = 1.818 > T_unc = 1.5/4.1 + 1/2.1 = 0.842; m_S = 1/1.5 = 0.667, m_R = 1/4: reset,
               rho_S -> 0.668, uncommitted commits node 1.
      learn C: T_A = 1.5/1.6 + 1/1.1 = 1.847 > T_B = 1.818 > T_unc = 2.75/4.1 + 1/2.1 = 1.147.
               A: m_S = 1.5/2.75 = 0.545, m_R = 1/4: reset, rho_S -> 0.546 (0.745 with psi 0.2);
               B: m_S = 1/2.75 = 0.364 < rho_S: skipped (it would resonate without tracking); commit node 2.
    """
    f = _field(4, 2, **params)
    assert f.learn([0.5, 0.5, 0, 0], 0, 0.875) == 0
    assert f.learn([1, 0.5, 0, 0], 0, 0.125) == 1
    assert f.learn([1, 0.75, 1, 0], 0, 0.875) == 2
    return f


def test_match_tracking_skips_lower_state_match_and_resonates_later():
    """Probe P = (1, 1, 0, 0), a0, q 7/8. Choice order A (1.847), B (1.818), C (1.523), uncommitted (0.964).
    A fails on reward with m_S = 3/4 -> rho_S = 0.751; B (m_S = 1/2) is skipped; C (m_S = 7/8) resonates."""
    f = _tracking_field()
    # T_A = 1.5/1.6 + 1/1.1 = 1.847; T_B = 1/1.1 + 1/1.1 = 1.818; T_C = 1.75/2.85 + 1/1.1 = 1.523;
    # T_unc = 2/4.1 + 1/2.1 = 0.964
    # A: m_S = 1.5/2 = 0.75, m_R = 1/8 + 1/8 = 1/4 < 0.5 -> reset, 0.75 > 0.2 -> rho_S = 0.751
    # B: m_S = 1/2 < 0.751 -> reset (no raise); C: m_S = 1.75/2 = 0.875 >= 0.751, m_A = 1, m_R = 1 -> resonance
    assert f.learn([1, 1, 0, 0], 0, 0.875) == 2
    assert f.n_nodes == 3
    # beta = 1: w_C <- P ^ w_C = (1, 3/4, 0, 0); the other nodes are untouched
    _assert_templates(
        f,
        [[0.5, 0.5, 0, 0], [1, 0.5, 0, 0], [1, 0.75, 0, 0]],
        [[1, 0]] * 3,
        [[0.875, 0.125], [0.125, 0.875], [0.875, 0.125]],
    )


def test_match_tracking_can_end_on_a_new_node():
    """Same field and probe with psi = 0.2: A's reset raises rho_S to 0.95, so B (1/2) and C (7/8) are both
    skipped and the uncommitted node commits node 3."""
    f = _tracking_field(psi=0.2)
    assert f.learn([1, 1, 0, 0], 0, 0.875) == 3
    assert f.n_nodes == 4


def test_skipped_node_resonates_without_a_failing_winner():
    """Control for the tracking tests: with node B alone, probe P resonates with B (m_S = 1/2 >= 0.2), so B was
    skipped above only because match tracking had raised the state vigilance."""
    f = _field(4, 2)
    f.learn([0.5, 0.5, 0, 0], 0, 0.875)
    # T_B = 1/1.1 + 1/1.1 = 1.818 > T_unc = 0.964; m_S = 1/2, m_A = 1, m_R = 1
    assert f.learn([1, 1, 0, 0], 0, 0.875) == 0


@pytest.mark.parametrize("beta", [1.0, 0.5])
@pytest.mark.parametrize("q_first, q_second", [(0.125, 0.875), (0.875, 0.125)])
def test_perfect_state_match_overwrites(beta, q_first, q_second):
    """Same state and action, very different q: the winner fails on reward (m_R = 1/4) with state match exactly
    1, so it is overwritten with the input (all channels, not blended by beta); n_nodes stays 1 and the value is
    replaced, in particular it can rise."""
    f = _field(4, 2, beta=beta)
    s = [0.25, 0.75, 0.5, 0.5]
    assert f.learn(s, 1, q_first) == 0
    # m_S = 1, m_A = 1, m_R = 1/8 + 1/8 = 1/4 < 0.5
    assert f.learn(s, 1, q_second) == 0
    assert f.n_nodes == 1
    np.testing.assert_array_equal(f.node_values(), [q_second])
    _assert_templates(f, [s], [[0, 1]], [[q_second, 1 - q_second]])


def test_perfect_state_match_on_a_larger_template():
    """x_S <= w_S also gives m_S = 1: the overwrite replaces the larger template by the (smaller) input."""
    f = _field(2, 2)
    f.learn([0.75, 0.75], 0, 0.875)
    # x = (1/2, 1/4): |x ^ w| = 3/4 = |x| -> m_S = 1; m_R = 1/8 + 1/8 = 1/4 < 0.5 -> overwrite
    assert f.learn([0.5, 0.25], 0, 0.125) == 0
    _assert_templates(f, [[0.5, 0.25]], [[1, 0]], [[0.125, 0.875]])


# 0.1 added sequentially eight times is 0.7999999999999999, while numpy's pairwise 1-D sum of eight 0.1 gives 0.8:
# a state whose |x_S| depends on the summation order. The field must still see m_S = 1 for a node whose template
# equals the state (x_S <= w_S), and for the uncommitted node.
ROUNDING_STATE = [0.1] * 8


@pytest.mark.timeout(10)
def test_perfect_state_match_is_exact_whatever_the_summation_order():
    """Regression: a repeat of a node's exact state with a very different q must overwrite that node (m_S = 1),
    even when |x_S| rounds differently under different summation orders; n_nodes stays 1."""
    f = _field(8, 2)
    assert f.learn(ROUNDING_STATE, 0, 0.875) == 0
    # m_S = 1 exactly (x_S = w_S), m_A = 1, m_R = 1/8 + 1/8 = 1/4 < 0.5 -> perfect-state-match overwrite
    assert f.learn(ROUNDING_STATE, 0, 0.125) == 0
    assert f.n_nodes == 1
    np.testing.assert_array_equal(f.node_values(), [0.125])


@pytest.mark.timeout(10)
def test_uncommitted_node_resonates_after_vigilance_reaches_one():
    """Regression: when match tracking raises rho_S to 1, the uncommitted node (m_S = 1) must still resonate.
    Node 0 = (0.1, ..., 0.1, 0.0999): x = (0.1,)*8 has m_S = (0.8 - 0.0001)/0.8 = 0.999875 and fails on reward,
    so rho_S = min(0.999875 + 0.001, 1) = 1 and the search must commit node 1."""
    f = _field(8, 2)
    f.learn([0.1] * 7 + [0.0999], 0, 0.875)
    # T_0 = 0.7999/(0.1 + 0.7999) + 1/1.1 = 1.80 > T_unc = 0.8/8.1 + 1/2.1 = 0.575
    assert f.learn(ROUNDING_STATE, 0, 0.125) == 1
    assert f.n_nodes == 2
    # The same search in prediction (rho_predict) and direct access must end, too. Node 0 with q 1/4:
    # predict, R = (1, 1): m_R = (1/4 + 3/4) / 2 = 1/2 < 0.6 -> reset, rho_S -> 1 -> uncommitted (initial_q 0.5);
    # direct access, R = (1, 0): m_R = 1/4 < 0.5 -> reset, rho_S -> 1 -> uncommitted -> None
    g = _field(8, 2, rho_predict=(0.2, 0.0, 0.6))
    g.learn([0.1] * 7 + [0.0999], 0, 0.25)
    np.testing.assert_array_equal(g.predict(ROUNDING_STATE), [0.5, 0.5])
    assert g.direct_access(ROUNDING_STATE) is None


@pytest.mark.parametrize(
    "beta, w_s, w_r",
    [
        (1.0, [0.5, 0.5, 0.25], [0.5, 0.25]),  # w = x ^ w
        (0.5, [0.625, 0.5, 0.25], [0.625, 0.25]),  # w = 0.5 w + 0.5 (x ^ w)
        (0.25, [0.6875, 0.5, 0.25], [0.6875, 0.25]),  # w = 0.75 w + 0.25 (x ^ w)
    ],
)
def test_learning_at_resonance(beta, w_s, w_r):
    """w <- (1 - beta) w + beta (x ^ w) on every channel of the resonating node."""
    f = _field(3, 2, beta=beta)
    f.learn([0.75, 0.5, 0.25], 0, 0.75)
    # x = (1/2, 3/4, 1/4), q 1/2: x ^ w_S = (1/2, 1/2, 1/4), |.| = 1.25, m_S = 1.25/1.5 = 0.833;
    # x_R ^ w_R = (1/2, 1/4), m_R = 3/4; T_0 = 1.25/1.6 + 1/1.1 = 1.69 > T_unc = 1.5/3.1 + 1/2.1 = 0.96
    # beta 0.5:  w_S[0] = 0.5*0.75 + 0.5*0.5 = 0.625; w_R[0] = 0.5*0.75 + 0.5*0.5 = 0.625
    # beta 0.25: w_S[0] = 0.75*0.75 + 0.25*0.5 = 0.6875; w_R[0] = 0.6875; w_R[1] = 0.25 either way
    assert f.learn([0.5, 0.75, 0.25], 0, 0.5) == 0
    _assert_templates(f, [w_s], [[1, 0]], [w_r])


def test_resonance_never_raises_the_value():
    """With the 'lower' readout, resonance takes min(q, w_R[0]): presenting a higher q that still resonates
    leaves the value where it was (only the perfect-match overwrite can raise it)."""
    f = _field(3, 2)
    f.learn([0.75, 0.5, 0.25], 0, 0.75)
    f.learn([0.5, 0.75, 0.25], 0, 0.5)  # w_R = (1/2, 1/4), see test_learning_at_resonance
    # x = (3/4, 1/2, 1/4) vs w_S = (1/2, 1/2, 1/4): m_S = 1.25/1.5 < 1; x_R = (3/4, 1/4): m_R = 1/2 + 1/4 = 3/4
    assert f.learn([0.75, 0.5, 0.25], 0, 0.75) == 0
    np.testing.assert_array_equal(f.node_values(), [0.5])


@pytest.mark.parametrize(
    "beta, w_s, w_r",
    [
        (1.0, [0.5, 0.5, 0.25], [0.5, 0.5]),  # w_S = x ^ w_S; w_R = x_R
        (0.5, [0.625, 0.5, 0.25], [0.625, 0.375]),  # w_R = 0.5 (3/4, 1/4) + 0.5 (1/2, 1/2)
    ],
)
def test_value_moves_at_resonance(beta, w_s, w_r):
    """value_learning 'move': w_R <- (1 - beta) w_R + beta (q, 1 - q) on the resonating node, while the state
    and action templates learn by fuzzy AND as with 'widen' (the inputs of test_learning_at_resonance)."""
    f = _field(3, 2, beta=beta, value_learning="move")
    f.learn([0.75, 0.5, 0.25], 0, 0.75)
    assert f.learn([0.5, 0.75, 0.25], 0, 0.5) == 0
    _assert_templates(f, [w_s], [[1, 0]], [w_r])


def test_moved_value_follows_the_latest_q_up_and_down():
    """With 'move' and reward vigilance 0 a node that covers two states takes each new value, higher or lower
    (with 'widen' resonance never raises it: test_resonance_never_raises_the_value), and prediction in either
    state reads it."""
    f = _field(3, 2, value_learning="move", rho=(0.5, 1.0, 0.0))
    f.learn([0.75, 0.5, 0.25], 0, 0.25)
    # x = (1/2, 3/4, 1/4): m_S = 1.25 / 1.5 >= 0.5 on node 0 (before and after its box grows to (1/2, 1/2, 1/4)),
    # T_0 = 1.25/1.6 + 1/1.1 = 1.69 > T_unc = 0.96: node 0 resonates every time
    for q in (0.75, 0.125, 0.875):
        assert f.learn([0.5, 0.75, 0.25], 0, q) == 0
        np.testing.assert_array_equal(f.node_values(), [q])
    assert f.n_nodes == 1
    # action 0 reads node 0 in the first state too; action 1 reads the uncommitted node (initial_q)
    np.testing.assert_array_equal(f.predict([0.75, 0.5, 0.25]), [0.875, 0.5])


@pytest.mark.parametrize("beta", [1.0, 0.5])
def test_commitment_and_growth(beta):
    """The field starts empty (only the uncommitted node); the first learn commits node 0 with w = x exactly
    (whatever beta); an input failing the state vigilance commits node 1; capacity grows as needed."""
    f = CognitiveField(2, 2, FieldParams(beta=beta, rho=(0.5, 0.2, 0.5)), capacity=1)
    assert f.n_nodes == 0
    assert [t.shape for t in f.templates()] == [(0, 2), (0, 2), (0, 2)]
    assert f.learn([0.25, 0.75], 1, 0.625) == 0
    assert f.n_nodes == 1
    _assert_templates(f, [[0.25, 0.75]], [[0, 1]], [[0.625, 0.375]])
    # x = (7/8, 1/8): |x ^ w_0| = 1/4 + 1/8 = 3/8 -> m_S = 3/8 < 0.5; T_0 = 0.375/1.1 + 1/1.1 = 1.25 > T_unc = 0.952,
    # so node 0 is visited first and fails on state; the uncommitted node commits node 1
    assert f.learn([0.875, 0.125], 1, 0.625) == 1  # past the initial capacity of 1 (the arrays grew)
    assert f.n_nodes == 2
    _assert_templates(f, [[0.25, 0.75], [0.875, 0.125]], [[0, 1], [0, 1]], [[0.625, 0.375]] * 2)


def test_uncommitted_node_reads_initial_q():
    """An empty field predicts initial_q for every action, whatever the readout."""
    for readout in ("lower", "midpoint"):
        f = _field(3, 4, initial_q=0.3, readout=readout)
        np.testing.assert_array_equal(f.predict([0.1, 0.5, 0.9]), [0.3] * 4)
        np.testing.assert_array_equal(f.node_values(), np.empty(0))


@pytest.mark.parametrize("readout, expected", [("lower", 0.5), ("midpoint", 0.625)])
def test_value_readouts(readout, expected):
    """'lower' reads w_R[0]; 'midpoint' reads (w_R[0] + 1 - w_R[1]) / 2. After learning q 3/4 then q 1/2 the
    reward template is (1/2, 1/4): lower 1/2, midpoint (1/2 + 3/4) / 2 = 5/8."""
    f = _field(3, 2, readout=readout)
    f.learn([0.75, 0.5, 0.25], 0, 0.75)
    assert f.node_values()[0] == 0.75  # a fresh node (q, 1-q) reads q either way
    f.learn([0.5, 0.75, 0.25], 0, 0.5)
    np.testing.assert_array_equal(f.templates()[2], [[0.5, 0.25]])
    np.testing.assert_array_equal(f.node_values(), [expected])
    # predict at the node's own state, action 0: T_0 = 1.25/1.35 + 1/1.1 = 1.835 > T_unc = 1.25/3.1 + 1/2.1 = 0.88
    assert f.predict([0.5, 0.5, 0.25])[0] == expected


def _direct_field() -> CognitiveField:
    """n_actions 3. Node 0 = ((1/4, 3/4), a0, q 1/4) (low value); node 1 = ((1/2, 1/2), a2, q 7/8).
    Learning node 1: T_0 = 0.75/1.1 + 0 = 0.682 < T_unc = 1/2.1 + 1/3.1 = 0.799 -> commit."""
    f = _field(2, 3)
    assert f.learn([0.25, 0.75], 0, 0.25) == 0
    assert f.learn([0.5, 0.5], 2, 0.875) == 1
    return f


def test_direct_access_returns_action_of_high_value_node():
    """Direct access (A = all ones, R = (1, 0), alpha = 0.001, rho = (0.25, 0.1, 0.5)) returns the action of the
    resonating node; m_R = |(1,0) ^ w_R| = w_R[0] = Q, so the node needs Q >= 0.5."""
    f = _direct_field()
    before = f.templates()
    # s = (1/2, 1/2): T_0 = 0.75/1.001 + 1/1.001 = 1.748, T_1 = 1/1.001 + 1/1.001 = 1.998,
    # T_unc = 1/2.001 + 3/3.001 = 1.500 -> node 1; m_S = 1, m_A = 1/3 >= 0.1, m_R = 7/8 >= 0.5 -> action 2
    assert f.direct_access([0.5, 0.5]) == 2
    for got, want in zip(f.templates(), before):  # direct access does not learn
        np.testing.assert_array_equal(got, want)


def test_direct_access_none_on_low_value_winner_with_perfect_state_match():
    """At node 0's own state, node 0 wins (T_0 = 1.998 > T_1 = 1.748) and fails on reward (m_R = 1/4) with state
    match 1: the search stops there, so direct access answers None although node 1 has a high value."""
    assert _direct_field().direct_access([0.25, 0.75]) is None


def test_direct_access_none_for_empty_field_or_only_low_values():
    """An empty field and a field of low-value nodes only both answer None (the search ends on the uncommitted
    node)."""
    assert _field(2, 3).direct_access([0.5, 0.5]) is None
    f = _field(2, 3)
    f.learn([0.25, 0.75], 0, 0.25)
    # s = (1/2, 1/2): T_0 = 1.748 > T_unc = 1.500; m_S = 3/4, m_R = 1/4 -> reset, rho_S = 0.751; uncommitted
    assert f.direct_access([0.5, 0.5]) is None
    assert f.direct_access([0.875, 0.125]) is None


# ---------------------------------------------------------------------------------------------------------------
# 2. Properties over random inputs, against the reference loops
# ---------------------------------------------------------------------------------------------------------------

# name, state_dim, n_actions, state kind, params
CONFIGS = [
    ("defaults", 8, 4, "complement", {}),
    ("raw-high-vigilance", 6, 3, "uniform", dict(rho=(0.5, 0.2, 0.8))),
    ("beta-half", 10, 5, "complement", dict(beta=0.5, rho=(0.7, 0.5, 0.9))),
    ("beta-quarter-midpoint", 7, 2, "uniform", dict(beta=0.25, rho=(0.3, 0.2, 0.6), readout="midpoint", initial_q=0.3)),
    ("gamma-reward-rho-a-zero", 6, 3, "uniform", dict(gamma=(1.0, 0.5, 0.3), rho=(0.5, 0.0, 0.8), psi=0.05)),
    ("discrete-ties", 6, 3, "discrete", dict(rho=(0.3, 0.2, 0.75))),
    ("discrete-beta-half", 8, 4, "discrete", dict(beta=0.5, rho=(0.4, 0.2, 0.5), psi=0.0)),
    ("predict-vigilance", 8, 3, "complement", dict(rho=(0.4, 0.2, 0.7), rho_predict=(0.5, 0.5, 0.0))),
    ("predict-vigilance-reward", 6, 3, "uniform", dict(rho=(0.3, 0.2, 0.6), rho_predict=(0.2, 0.0, 0.6))),
    ("state-action-overwrite", 8, 3, "discrete", dict(rho=(0.6, 0.5, 0.8), overwrite="state_action")),
    ("exact-predict-state-overwrite", 6, 3, "discrete", dict(rho=(0.5, 0.2, 0.7), rho_predict=(1.0, 0.0, 0.0))),
    (
        "exact-state-action",
        8,
        4,
        "discrete",
        dict(rho=(1.0, 1.0, 1.0), rho_predict=(1.0, 1.0, 0.0), overwrite="state_action"),
    ),
    (
        "exact-predict-reward-vigilance",
        6,
        3,
        "discrete",
        dict(rho=(0.8, 0.5, 0.7), rho_predict=(1.0, 0.5, 0.6), overwrite="state_action"),
    ),
    (
        "exact-wide-state",
        70,
        3,
        "discrete",
        dict(rho=(1.0, 1.0, 1.0), rho_predict=(1.0, 1.0, 0.0), overwrite="state_action"),
    ),  # support in two words
    (
        "exact-learn-vigilant-predict",
        8,
        4,
        "discrete",
        dict(rho=(1.0, 1.0, 1.0), rho_predict=(0.7, 1.0, 0.0), overwrite="state_action"),
    ),
    (
        "value-move",
        8,
        3,
        "discrete",
        dict(rho=(0.6, 1.0, 0.5), rho_predict=(0.6, 1.0, 0.0), overwrite="state_action", value_learning="move"),
    ),
]
CONFIG_IDS = [c[0] for c in CONFIGS]


class _Stream:
    """Random (state, action, q) samples; a small pool of repeated states makes perfect matches happen."""

    def __init__(self, seed: int, state_dim: int, n_actions: int, kind: str) -> None:
        self.rng = np.random.default_rng(seed)
        self.dim, self.n_actions, self.kind = state_dim, n_actions, kind
        self.pool = [self.state() for _ in range(6)]

    def state(self) -> np.ndarray:
        rng = self.rng
        if self.kind == "complement":
            v = rng.random(self.dim // 2)
            return np.concatenate([v, 1.0 - v])
        if self.kind == "discrete":
            return rng.integers(0, 5, self.dim) / 4.0
        return rng.random(self.dim)

    def sample(self) -> tuple[np.ndarray, int, float]:
        rng = self.rng
        s = self.pool[rng.integers(len(self.pool))] if rng.random() < 0.3 else self.state()
        a = int(rng.integers(self.n_actions))
        q = float(rng.integers(0, 9) / 8.0) if self.kind == "discrete" else float(rng.random())
        return s, a, q


def _make(config, seed: int):
    _, dim, n_actions, kind, params = config
    return CognitiveField(dim, n_actions, FieldParams(**params), capacity=2), _Stream(seed, dim, n_actions, kind)


def _trained(config, seed: int, n_learns: int = 300) -> CognitiveField:
    f, stream = _make(config, seed)
    for _ in range(n_learns):
        f.learn(*stream.sample())
    return f


@pytest.mark.parametrize("config", CONFIGS, ids=CONFIG_IDS)
def test_learn_matches_reference_search(config):
    """Over 300 random learns, learn() returns the node the literal reference search picks (computed from
    templates() before the learn) and leaves exactly the templates the reference update rule gives."""
    f, stream = _make(config, seed=1)
    kinds = {"overwrite": 0, "commit": 0, "resonance": 0}
    for step in range(300):
        s, a, q = stream.sample()
        J, kind, expected = reference_learn(f.templates(), s, a, q, f.params)
        got = f.learn(s, a, q)
        assert got == J, f"step {step}: learn returned node {got}, reference search {J} ({kind})"
        for k, (g, e) in enumerate(zip(f.templates(), expected)):
            np.testing.assert_allclose(g, e, rtol=0, atol=1e-12, err_msg=f"step {step}, channel {k}")
        kinds[kind] += 1
    # the run exercised every outcome of the search
    assert all(kinds.values()), kinds


@pytest.mark.parametrize("config", CONFIGS, ids=CONFIG_IDS)
def test_weights_stay_in_unit_interval_and_never_rise(config):
    """After every learn all weights lie in [0, 1]; no weight of an existing committed node rises, except on the
    returned node when it was overwritten (its state match was 1, i.e. x_S <= w_S, and it now equals the input)
    or newly committed (n_nodes grew by one, the new node equals the input); every other node is untouched.
    With value_learning 'move' a resonating node's reward template moves to (q, 1 - q) and may rise: the rule
    then holds for the state and action templates."""
    f, stream = _make(config, seed=2)
    channels = 2 if f.params.value_learning == "move" else 3
    eye = np.eye(f.n_actions)
    for step in range(300):
        s, a, q = stream.sample()
        before, n = f.templates(), f.n_nodes
        j = f.learn(s, a, q)
        after = f.templates()
        x = (s, eye[a], np.array([q, 1 - q]))
        for k in range(3):
            assert np.all((after[k] >= 0) & (after[k] <= 1)), f"step {step}: channel {k} left [0, 1]"
            others = np.arange(n) != j
            np.testing.assert_array_equal(after[k][:n][others], before[k][others])
        if j == n:
            assert f.n_nodes == n + 1
            for k in range(3):
                np.testing.assert_array_equal(after[k][j], x[k])
            continue
        assert f.n_nodes == n
        if not all(np.all(after[k][j] <= before[k][j]) for k in range(channels)):
            assert np.all(s <= before[0][j]), f"step {step}: node {j} rose without a perfect state match"
            for k in range(3):
                np.testing.assert_array_equal(after[k][j], x[k])


@pytest.mark.parametrize("config", CONFIGS, ids=CONFIG_IDS)
def test_predict_and_direct_access_match_reference(config):
    """During random learning, predict() (fast path or vigilant search) equals the per-action reference loop and
    direct_access() equals the reference search with A = all ones, R = (1, 0), on fresh random states."""
    f, stream = _make(config, seed=3)
    for step in range(300):
        f.learn(*stream.sample())
        if step % 10 == 0:
            for _ in range(5):
                s = stream.state()
                np.testing.assert_array_equal(f.predict(s), reference_predict(f, s), err_msg=f"step {step}")
                assert f.direct_access(s) == reference_direct_access(f, s), f"step {step}"
    values = f.predict(stream.state())
    assert values.shape == (f.n_actions,) and np.all((values >= 0) & (values <= 1))


# ---------------------------------------------------------------------------------------------------------------
# 3. Snapshots
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("config", CONFIGS, ids=CONFIG_IDS)
def test_snapshot_round_trip(config):
    """from_bytes(to_bytes()) reproduces n_nodes, templates, node values, params, predictions, direct access and
    all later learning exactly."""
    f = _trained(config, seed=4)
    g = CognitiveField.from_bytes(f.to_bytes())
    assert (g.state_dim, g.n_actions, g.n_nodes) == (f.state_dim, f.n_actions, f.n_nodes)
    assert g.params == f.params
    for a, b in zip(g.templates(), f.templates()):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(g.node_values(), f.node_values())
    stream = _Stream(5, f.state_dim, f.n_actions, config[3])
    for _ in range(200):
        s = stream.state()
        np.testing.assert_array_equal(g.predict(s), f.predict(s))
        assert g.direct_access(s) == f.direct_access(s)
    for _ in range(50):
        sample = stream.sample()
        assert g.learn(*sample) == f.learn(*sample)
    assert g.to_bytes() == f.to_bytes()


def test_snapshot_of_empty_field():
    """An empty field round-trips to an empty field that still predicts initial_q."""
    f = _field(3, 2, initial_q=0.25)
    g = CognitiveField.from_bytes(f.to_bytes())
    assert g.n_nodes == 0 and g.params == f.params
    np.testing.assert_array_equal(g.predict([0.5, 0.5, 0.5]), [0.25, 0.25])


def _blob() -> bytes:
    return _trained(CONFIGS[0], seed=6, n_learns=50).to_bytes()


def _reseal(body: Any, **envelope) -> bytes:
    """An envelope around a (possibly malformed) payload with a correct checksum."""
    payload = msgpack.packb(body, use_bin_type=True)
    env = {
        "format": "falconet.cognitive_field",
        "version": 1,
        "sha256": hashlib.sha256(payload).hexdigest(),
        "payload": payload,
    }
    env.update(envelope)
    return msgpack.packb(env, use_bin_type=True)


def test_snapshot_flipped_payload_byte():
    """A flipped byte inside the payload is caught by the checksum."""
    blob = bytearray(_blob())
    payload = msgpack.unpackb(bytes(blob))["payload"]
    start = bytes(blob).find(payload)
    for offset in (0, len(payload) // 2, len(payload) - 1):
        bad = bytearray(blob)
        bad[start + offset] ^= 0xFF
        with pytest.raises(SnapshotError, match="checksum mismatch"):
            CognitiveField.from_bytes(bytes(bad))


@pytest.mark.parametrize("keep", [0, 1, 10, 0.5, -1])
def test_snapshot_truncated(keep):
    """A truncated snapshot is rejected as invalid msgpack."""
    blob = _blob()
    cut = blob[: int(len(blob) * keep)] if isinstance(keep, float) else blob[:keep]
    with pytest.raises(SnapshotError, match="not valid msgpack"):
        CognitiveField.from_bytes(cut)


@pytest.mark.parametrize("seed", range(20))
def test_snapshot_random_garbage(seed):
    """Random bytes are rejected with a SnapshotError (a ValueError) naming the problem."""
    garbage = np.random.default_rng(seed).bytes(int(np.random.default_rng(seed).integers(1, 400)))
    with pytest.raises(ValueError, match="not valid msgpack|not a falconet field snapshot|checksum") as info:
        CognitiveField.from_bytes(garbage)
    assert isinstance(info.value, SnapshotError)


@pytest.mark.parametrize(
    "foreign",
    [
        {"format": "someone.else", "version": 1, "payload": b""},
        {"version": 1, "payload": b""},
        [1, 2, 3],
        42,
    ],
)
def test_snapshot_foreign_format(foreign):
    """Valid msgpack that is not a falconet field snapshot is rejected as such."""
    with pytest.raises(SnapshotError, match="not a falconet field snapshot"):
        CognitiveField.from_bytes(msgpack.packb(foreign, use_bin_type=True))


@pytest.mark.parametrize("version", [0, 2, "1", None])
def test_snapshot_wrong_version(version):
    """Another snapshot version is rejected and named."""
    env = msgpack.unpackb(_blob())
    env["version"] = version
    with pytest.raises(SnapshotError, match=f"unsupported snapshot version {version!r}"):
        CognitiveField.from_bytes(msgpack.packb(env, use_bin_type=True))


def test_snapshot_malformed_payload_with_valid_checksum():
    """A payload that passes the checksum but is inconsistent (missing key, wrong shape, bad params, weights
    outside [0, 1], not a map) is still a SnapshotError."""
    body = msgpack.unpackb(msgpack.unpackb(_blob())["payload"])
    missing = {k: v for k, v in body.items() if k != "w_action"}
    with pytest.raises(SnapshotError, match="malformed"):
        CognitiveField.from_bytes(_reseal(missing))
    with pytest.raises(SnapshotError, match="malformed"):
        CognitiveField.from_bytes(_reseal({**body, "n_nodes": body["n_nodes"] + 1}))
    with pytest.raises(SnapshotError, match="malformed"):
        CognitiveField.from_bytes(_reseal({**body, "params": {**body["params"], "beta": 2.0}}))
    with pytest.raises(SnapshotError, match="malformed"):
        CognitiveField.from_bytes(_reseal([1, 2, 3]))
    w = np.frombuffer(body["w_state"], "<f8").copy()
    w[0] = 1.5
    with pytest.raises(SnapshotError, match="w_state holds values outside"):
        CognitiveField.from_bytes(_reseal({**body, "w_state": w.tobytes()}))
    with pytest.raises(SnapshotError, match="checksum"):
        CognitiveField.from_bytes(_reseal(body, sha256="0" * 64))


@pytest.mark.parametrize(
    "change",
    [
        dict(n_nodes=-1),
        dict(state_dim=0, n_nodes=0, w_state=b"", w_action=b"", w_reward=b""),
    ],
)
def test_snapshot_impossible_dimensions_with_valid_checksum(change):
    """A checksummed payload with impossible dimensions should be a SnapshotError like other malformed ones."""
    f = _field(8, 3)
    f.learn([0.5] * 8, 0, 0.5)
    body = msgpack.unpackb(msgpack.unpackb(f.to_bytes())["payload"])
    with pytest.raises(SnapshotError, match="impossible sizes"):
        CognitiveField.from_bytes(_reseal({**body, **change}))


def test_snapshot_not_bytes():
    """Only bytes-like input is accepted."""
    text: Any = "not bytes"
    with pytest.raises(SnapshotError, match="snapshot must be bytes"):
        CognitiveField.from_bytes(text)


# ---------------------------------------------------------------------------------------------------------------
# 4. Input and parameter validation
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("as_array", [False, True], ids=["list", "float64"])
@pytest.mark.parametrize("method", ["predict", "direct_access", "learn"])
@pytest.mark.parametrize(
    "state, message",
    [
        ([0.5, 0.5], r"state must have shape \(3,\), got \(2,\)"),
        ([[0.5, 0.5, 0.5]], r"state must have shape \(3,\), got \(1, 3\)"),
        ([0.5, np.nan, 0.5], "state contains NaN at index 1"),
        ([0.5, 0.5, 1.5], r"state values must lie in \[0, 1\]; index 2 is .*1\.5"),
        ([-0.1, 0.5, 0.5], r"state values must lie in \[0, 1\]; index 0 is .*-0\.1"),
        ([0.5, np.inf, 0.5], r"state values must lie in \[0, 1\]; index 1 is .*inf"),
    ],
)
def test_bad_state_rejected(as_array, method, state, message):
    """predict, direct_access and learn reject a state of the wrong shape, with NaN or outside [0, 1], given as
    a list or as a float64 array (which predict hands to the kernels unconverted, and they check)."""
    f = _field(3, 2)
    f.learn([0.5, 0.5, 0.5], 0, 0.5)
    if as_array:
        state = np.array(state, np.float64)
    args = (state, 0, 0.5) if method == "learn" else (state,)
    with pytest.raises(ValueError, match=message):
        getattr(f, method)(*args)
    assert f.n_nodes == 1


@pytest.mark.parametrize("params", [{}, {"rho_predict": (1.0, 0.0, 0.0)}, {"rho_predict": (0.5, 0.0, 0.0)}])
def test_predict_takes_any_float64_vector_and_converts_the_rest(params):
    """A strided, read-only or non-float64 state gives the predictions of its contiguous float64 copy, on every
    prediction path (no vigilance, state vigilance 1, a search); each result is an array of its own."""
    rng = np.random.default_rng(5)
    f = _field(4, 3, rho=(0.7, 0.2, 0.5), **params)
    for _ in range(40):
        f.learn(np.round(rng.random(4), 1), int(rng.integers(3)), float(rng.random()))
    for x in np.round(rng.random((10, 4)), 1):
        want = f.predict(x.copy())
        strided = np.repeat(x, 2)[::2]
        readonly = x.copy()
        readonly.flags.writeable = False
        for state in (strided, readonly, list(x), x[None, :][0]):
            np.testing.assert_array_equal(f.predict(state), want)
        assert f.predict(x) is not f.predict(x)
    exact = [0.5, 0.25, 0.0, 1.0]  # float32 holds these exactly
    np.testing.assert_array_equal(f.predict(np.array(exact, np.float32)), f.predict(np.array(exact)))
    np.testing.assert_array_equal(f.predict(np.zeros(4, np.int64)), f.predict(np.zeros(4)))
    with pytest.raises(ValueError, match=r"state must have shape \(4,\), got \(2, 2\)"):
        f.predict(np.full((2, 2), 0.5))
    with pytest.raises(ValueError, match=r"state must have shape \(4,\), got \(3,\)"):
        f.predict(np.full(3, 0.5))
    with pytest.raises(ValueError, match="state contains NaN at index 2"):
        f.predict(np.array([0.5, 0.5, np.nan, 0.5]))
    with pytest.raises(ValueError, match=r"index 3 is 1\.5"):
        f.predict(np.array([0.5, 9.0, 0.5, 9.0, 0.5, 9.0, 1.5, 9.0])[::2])  # strided: the kernel checks it


@pytest.mark.parametrize(
    "action, message",
    [
        (2, r"action 2 out of range \[0, 2\)"),
        (-1, r"action -1 out of range \[0, 2\)"),
        (1.0, "action must be an int, got float"),
        (True, "action must be an int, got bool"),
        ("0", "action must be an int, got str"),
    ],
)
def test_bad_action_rejected(action, message):
    """learn rejects an action out of range or not an int (bools included)."""
    with pytest.raises(ValueError, match=message):
        _field(3, 2).learn([0.5, 0.5, 0.5], action, 0.5)


def test_numpy_int_action_accepted():
    """A numpy integer is a valid action."""
    assert _field(3, 2).learn([0.5, 0.5, 0.5], np.int64(1), 0.5) == 0


@pytest.mark.parametrize("q", [-0.01, 1.01, float("nan"), float("inf"), None, "high"])
def test_bad_q_rejected(q):
    """learn rejects q outside [0, 1], NaN, and non-numbers, naming q; the field is unchanged."""
    f = _field(3, 2)
    with pytest.raises(ValueError, match=r"q must be a number in \[0, 1\]"):
        f.learn([0.5, 0.5, 0.5], 0, q)
    assert f.n_nodes == 0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(state_dim=0), "state_dim must be a positive int"),
        (dict(n_actions=2.0), "n_actions must be a positive int"),
        (dict(capacity=0), "capacity must be a positive int"),
        (dict(params={"beta": 1.0}), "params must be a FieldParams"),
    ],
)
def test_bad_field_construction_rejected(kwargs, message):
    """The constructor names a bad dimension, capacity or params object."""
    args = dict(state_dim=3, n_actions=2) | kwargs
    with pytest.raises(ValueError, match=message):
        CognitiveField(**args)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(alpha=(-0.1, 0.1, 0.1)), r"FieldParams\.alpha must be every entry > 0"),
        (dict(alpha=(0.1, 0.1)), r"FieldParams\.alpha must be a \(state, action, reward\) triple"),
        (dict(gamma=(0.0, 0.0, 1.0)), r"FieldParams\.gamma"),
        (dict(rho=(0.2, 1.1, 0.5)), r"FieldParams\.rho must be entries in \[0, 1\]"),
        (dict(rho_predict=(-0.1, 0, 0)), r"FieldParams\.rho_predict"),
        (dict(direct_rho=(0.25, 0.1, 2)), r"FieldParams\.direct_rho"),
        (dict(beta=0.0), r"FieldParams\.beta must be in \(0, 1\]"),
        (dict(psi=1.0), r"FieldParams\.psi must be in \[0, 1\)"),
        (dict(initial_q=1.5), r"FieldParams\.initial_q"),
        (dict(readout="upper"), r"FieldParams\.readout must be one of"),
        (dict(value_learning="track"), r"FieldParams\.value_learning must be one of \('widen', 'move'\)"),
        (dict(td_rule="td_lambda"), r"FieldParams\.td_rule must be one of \('q_learning', 'sarsa'\)"),
        (dict(eta=float("nan")), r"FieldParams\.eta must be a finite number"),
        (dict(discount="0.9"), r"FieldParams\.discount must be a finite number"),
        (dict(bounded=1), r"FieldParams\.bounded must be a bool"),
        (dict(epsilon_decay=-0.1), r"FieldParams\.epsilon_decay"),
    ],
)
def test_bad_field_params_rejected(kwargs, message):
    """FieldParams rejects out-of-range or mistyped values with a message naming the parameter."""
    with pytest.raises(ValueError, match=message):
        FieldParams(**kwargs)


def test_field_params_dict_round_trip_and_unknown_key():
    """to_dict/from_dict round-trip; an unknown key in from_dict is named; replace() validates."""
    p = FieldParams(rho=(0.2, 0.2, 0.9), beta=0.5, readout="midpoint")
    assert FieldParams.from_dict(p.to_dict()) == p
    with pytest.raises(ValueError, match=r"unknown FieldParams key\(s\): bogus, zeta"):
        FieldParams.from_dict({**p.to_dict(), "zeta": 1, "bogus": 2})
    with pytest.raises(ValueError, match=r"FieldParams\.rho"):
        p.replace(rho=(0.2, 0.2, 1.5))


def test_field_params_dict_leaves_out_value_learning_at_its_default():
    """to_dict() leaves value_learning out while it is 'widen' (a field, run identity or summary at the default
    is written as before it existed) and from_dict() without it reads 'widen', so a snapshot written before
    loads; 'move' is written and read back."""
    assert "value_learning" not in FieldParams().to_dict()
    assert FieldParams.from_dict(FieldParams().to_dict()).value_learning == "widen"
    moved = FieldParams(value_learning="move", rho=(0.8, 1.0, 0.0))
    assert moved.to_dict()["value_learning"] == "move"
    assert FieldParams.from_dict(moved.to_dict()) == moved
    assert moved.replace(value_learning="widen").to_dict() == FieldParams(rho=(0.8, 1.0, 0.0)).to_dict()


def test_predict_many_equals_predict_one_by_one():
    """predict_many over a batch gives exactly the rows predict gives, with and without prediction vigilance."""
    rng = np.random.default_rng(11)
    for params in (FieldParams(rho=(0.6, 0.2, 0.7)), FieldParams(rho=(0.6, 0.2, 0.7), rho_predict=(0.3, 0, 0))):
        f = CognitiveField(7, 4, params)
        for _ in range(150):
            f.learn(rng.random(7), int(rng.integers(4)), float(rng.random()))
        batch = rng.random((9, 7))
        assert np.array_equal(f.predict_many(batch), np.stack([f.predict(x) for x in batch]))
    with pytest.raises(ValueError, match="states must have shape"):
        f.predict_many(np.zeros(7))


def test_exact_prediction_vigilance_reads_initial_q_for_unseen_pairs():
    """With rho = (1, 1, 1), rho_predict = (1, 1, 0) and 'state_action' overwrite every visited (state, action)
    keeps its own node: a seen pair reads its value, an unseen action of a seen state and every action of an
    unseen state read initial_q. Without the prediction vigilance an unseen action reads a neighbour's value."""
    exact = dict(rho=(1.0, 1.0, 1.0), overwrite="state_action")
    f = _field(2, 3, rho_predict=(1.0, 1.0, 0.0), **exact)
    f.learn([0.25, 0.75], 0, 0.875)
    f.learn([0.25, 0.75], 1, 0.125)
    f.learn([0.25, 0.75], 0, 0.75)  # same pair, other value: overwritten in place, no new node
    assert f.n_nodes == 2
    np.testing.assert_array_equal(f.predict([0.25, 0.75]), [0.75, 0.125, 0.5])
    np.testing.assert_array_equal(f.predict([0.5, 0.5]), [0.5, 0.5, 0.5])
    g = _field(2, 3, **exact)
    for a, q in ((0, 0.875), (1, 0.125)):
        g.learn([0.25, 0.75], a, q)
    assert g.predict([0.25, 0.75])[2] != 0.5


def test_snapshot_reload_keeps_the_cached_sums_bit_for_bit():
    """A field rebuilt from a snapshot computes exactly what the original computes: the per-node sums that the
    choice uses are recomputed identically (a resumed run must equal an uninterrupted one bit for bit)."""
    rng = np.random.default_rng(5)
    f = CognitiveField(21, 5, FieldParams(rho=(0.2, 0.2, 0.9)))
    for _ in range(400):
        v = rng.random(10)
        f.learn(np.concatenate([v, 1 - v, [rng.random()]]), int(rng.integers(5)), float(rng.random()))
    g = CognitiveField.from_bytes(f.to_bytes())
    assert np.array_equal(g._norm[:, : g.n_nodes], f._norm[:, : f.n_nodes])
    assert np.array_equal(g._inv_s[: g.n_nodes], f._inv_s[: f.n_nodes])
    assert np.array_equal(g._act[:, : g.n_nodes], f._act[:, : f.n_nodes])
    for _ in range(50):
        s = rng.random(21)
        assert np.array_equal(f.predict(s), g.predict(s))
        a, q = int(rng.integers(5)), float(rng.random())
        assert f.learn(s, a, q) == g.learn(s, a, q)


# ---------------------------------------------------------------------------------------------------------------
# 5. The compiled kernels against the numpy reference implementation
# ---------------------------------------------------------------------------------------------------------------


def _assert_same_field(compiled: CognitiveField, reference: NumpyField, context: str) -> None:
    """Same node count, templates and values (within 1e-12; in practice bit for bit)."""
    assert compiled.n_nodes == reference.n_nodes, context
    for k, (got, want) in enumerate(zip(compiled.templates(), reference.templates())):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12, err_msg=f"{context}, channel {k}")
    np.testing.assert_allclose(compiled.node_values(), reference.node_values(), rtol=0, atol=1e-12, err_msg=context)


def _run_both(config, seed: int, n_ops: int, check_every: int) -> tuple[CognitiveField, NumpyField]:
    """Drive a compiled field and a NumpyField with the same random stream of learns, predicts, batch predicts
    and direct accesses; every result must agree."""
    _, dim, n_actions, kind, params = config
    fields = (
        CognitiveField(dim, n_actions, FieldParams(**params), capacity=2),
        NumpyField(dim, n_actions, FieldParams(**params), capacity=2),
    )
    stream = _Stream(seed, dim, n_actions, kind)
    for step in range(n_ops):
        sample = stream.sample()
        got, want = (f.learn(*sample) for f in fields)
        assert got == want, f"step {step}: compiled learn returned {got}, numpy {want}"
        if step % check_every == 0:
            batch = np.stack([stream.state() for _ in range(3)] + [sample[0]])
            for s in batch:
                np.testing.assert_array_equal(fields[0].predict(s), fields[1].predict(s), err_msg=f"step {step}")
                assert fields[0].direct_access(s) == fields[1].direct_access(s), f"step {step}"
            np.testing.assert_array_equal(fields[0].predict_many(batch), fields[1].predict_many(batch))
            _assert_same_field(*fields, f"step {step}")
    _assert_same_field(*fields, "end")
    return fields


@pytest.mark.parametrize("config", CONFIGS, ids=CONFIG_IDS)
def test_compiled_field_equals_numpy_reference(config):
    """On every property configuration the compiled field and the numpy reference give the same winners, node
    counts, values, predictions and direct accesses over a random stream, and the same snapshot bytes."""
    compiled, reference = _run_both(config, seed=7, n_ops=400, check_every=7)
    assert compiled.to_bytes() == reference.to_bytes()


# overwrite mode x (learning vigilance, prediction vigilance): generalising, exact, and vigilant prediction
LONG_SETTINGS = [
    (overwrite, name, rho, rho_predict)
    for overwrite in ("state", "state_action")
    for name, rho, rho_predict in (
        ("generalising", (0.2, 0.2, 0.9), (0.0, 0.0, 0.0)),
        ("generalising-vigilant-predict", (0.5, 0.2, 0.8), (0.4, 0.2, 0.5)),
        ("exact", (1.0, 1.0, 1.0), (1.0, 1.0, 0.0)),
        ("exact-learn-reward-predict", (1.0, 0.5, 0.9), (1.0, 0.5, 0.6)),
    )
]


@pytest.mark.parametrize(
    "overwrite, name, rho, rho_predict", LONG_SETTINGS, ids=[f"{s[0]}-{s[1]}" for s in LONG_SETTINGS]
)
def test_compiled_field_equals_numpy_reference_long_run(overwrite, name, rho, rho_predict):
    """A long random run (3,000 learns, with predictions and direct accesses along the way) per overwrite mode
    and vigilance setting: the compiled field and the numpy reference never differ."""
    params = dict(rho=rho, rho_predict=rho_predict, overwrite=overwrite, alpha=(0.5, 0.5, 0.5), readout="midpoint")
    compiled, _ = _run_both((name, 12, 5, "discrete", params), seed=8, n_ops=3000, check_every=25)
    assert compiled.n_nodes > 100  # the field grew well beyond the first few nodes


TIE_PATHS = [
    ("plain-predict", dict()),
    ("exact-predict", dict(rho=(1.0, 1.0, 1.0), rho_predict=(1.0, 0.0, 0.0))),
    ("exact-predict-state-action", dict(rho=(1.0, 1.0, 1.0), rho_predict=(1.0, 1.0, 0.0), overwrite="state_action")),
    ("search-predict", dict(rho_predict=(0.5, 0.0, 0.0))),
]


@pytest.mark.parametrize("cls", [CognitiveField, NumpyField], ids=["compiled", "numpy"])
@pytest.mark.parametrize("path, params", TIE_PATHS, ids=[p[0] for p in TIE_PATHS])
def test_choice_tie_goes_to_the_lowest_index_in_every_path(cls, path, params):
    """Nodes 1 and 2 hold the same state and action templates (so the same choice value for every input) but
    different values; node 0 is elsewhere. Predict, learn and direct access all take node 1, the lower index of
    the tied pair, in every path, as the reference loops do."""
    p = FieldParams(**params)
    state = [0.25, 0.75, 0.5, 0.5]
    f = field_from_nodes(
        p,
        [[1.0, 0.0, 0.0, 1.0], state, state],
        [[0, 1], [1, 0], [1, 0]],
        [[0.125, 0.875], [0.75, 0.25], [0.375, 0.625]],
        cls,
    )
    np.testing.assert_array_equal(f.predict(state), reference_predict(f, state))
    assert f.predict(state)[0] == _readout([0.75, 0.25], p)  # node 1, not node 2
    np.testing.assert_array_equal(f.predict_many(np.array([state])), [f.predict(state)])
    J, kind, _ = reference_learn(f.templates(), state, 0, 0.75, p)
    assert J == 1 and kind == "resonance"
    assert f.learn(state, 0, 0.75) == 1


@pytest.mark.parametrize("cls", [CognitiveField, NumpyField], ids=["compiled", "numpy"])
@pytest.mark.parametrize("rho_s", [0.25, 1.0])
def test_direct_access_tie_goes_to_the_lowest_index(cls, rho_s):
    """Direct access presents A = all ones: nodes 0 and 1 with the same state template and one action each tie on
    choice; both resonate, and the search takes node 0, so direct access answers node 0's action (1)."""
    p = FieldParams(direct_rho=(rho_s, 0.1, 0.5))
    state = [0.25, 0.75, 0.5, 0.5]
    f = field_from_nodes(p, [state, state], [[0, 1], [1, 0]], [[0.75, 0.25], [0.875, 0.125]], cls)
    assert reference_direct_access(f, state) == 1
    assert f.direct_access(state) == 1


@pytest.mark.parametrize("cls", [CognitiveField, NumpyField], ids=["compiled", "numpy"])
def test_pickled_and_copied_field_learns_like_the_original(cls):
    """A pickled or deep-copied field is independent of the original and learns, predicts and snapshots exactly
    like it (the copies' channel views point at their own buffer)."""
    import copy
    import pickle

    f = cls(6, 3, FieldParams(rho=(0.5, 0.2, 0.8)))
    stream = _Stream(12, 6, 3, "discrete")
    for _ in range(100):
        f.learn(*stream.sample())
    copies = [pickle.loads(pickle.dumps(f)), copy.deepcopy(f)]
    for _ in range(200):
        sample = stream.sample()
        results = {g.learn(*sample) for g in (f, *copies)}
        assert len(results) == 1
    for g in copies:
        assert g.to_bytes() == f.to_bytes() and type(g) is cls
        np.testing.assert_array_equal(g.templates()[0], f.templates()[0])
        s = stream.state()
        np.testing.assert_array_equal(g.predict(s), f.predict(s))
    before = f.templates()[0].copy()
    copies[0].learn(stream.state(), 0, 0.5)
    np.testing.assert_array_equal(f.templates()[0], before)
