"""TDFalconLearner: TD rules, targets, terminal values, exploration schedule and masks (docs/model.md, section 2)."""

import numpy as np
import pytest

from agent_node.learner import TDFalconLearner
from policy_store.params import FieldParams


class TableField:
    """A stand-in field for unit tests: fixed Q vectors per state, and a log of learn calls."""

    def __init__(self, table: dict[bytes, np.ndarray]) -> None:
        self.table = table
        self.learned: list[tuple[bytes, int, float]] = []

    def predict(self, state: np.ndarray) -> np.ndarray:
        return self.table[state.tobytes()].copy()

    def learn(self, state: np.ndarray, action: int, q: float) -> int:
        self.learned.append((state.tobytes(), action, q))
        return 0


S0, S1 = np.array([0.0, 1.0]), np.array([1.0, 0.0])


def make(params: FieldParams, q0=(0.4, 0.6, 0.5), q1=(0.2, 0.9, 0.3), seed: int = 0):
    field = TableField({S0.tobytes(): np.array(q0), S1.tobytes(): np.array(q1)})
    return field, TDFalconLearner(field, 3, params, np.random.default_rng(seed))


def test_bounded_rule_keeps_q_in_unit_interval():
    """Q + eta*delta*(1-Q), for any Q in [0,1] and any target in [0, 1+g], stays in [0, 1]."""
    rng = np.random.default_rng(1)
    for eta in (0.1, 0.5, 1.0):
        _, learner = make(FieldParams(eta=eta))
        for q, target in zip(rng.random(2000), rng.random(2000) * 1.9):
            assert 0.0 <= learner.td_update(q, target) <= 1.0


def test_bounded_and_unbounded_rules_on_numbers():
    """Q=0.4, target 0.8, eta 0.5: bounded 0.4 + 0.5*0.4*0.6 = 0.52; unbounded 0.4 + 0.5*0.4 = 0.6."""
    _, bounded = make(FieldParams(eta=0.5, bounded=True))
    _, unbounded = make(FieldParams(eta=0.5, bounded=False))
    assert bounded.td_update(0.4, 0.8) == pytest.approx(0.52)
    assert unbounded.td_update(0.4, 0.8) == pytest.approx(0.6)
    assert unbounded.td_update(0.9, 1.9) == 1.0  # clipped


@pytest.mark.parametrize("rule", ["q_learning", "sarsa"])
def test_td_targets_q_learning_vs_sarsa(rule):
    """From S0 take a, get r=0.1, land in S1: Q-learning bootstraps max Q(S1)=0.9, SARSA Q(S1, a')."""
    params = FieldParams(td_rule=rule, epsilon_start=1.0, epsilon_min=1.0, eta=0.5, discount=0.9)
    field, learner = make(params, seed=3)
    a0 = learner.start(S0)
    a1 = learner.step(0.1, S1)
    q1 = np.array([0.2, 0.9, 0.3])
    bootstrap = q1.max() if rule == "q_learning" else q1[a1]
    q_sa = [0.4, 0.6, 0.5][a0]
    expected = q_sa + 0.5 * (0.1 + 0.9 * bootstrap - q_sa) * (1 - q_sa)
    assert field.learned == [(S0.tobytes(), a0, pytest.approx(expected))]


def test_sarsa_and_q_learning_differ_when_exploring():
    """Over many explored transitions, SARSA's targets differ from Q-learning's (the rule is used)."""
    targets = {}
    for rule in ("q_learning", "sarsa"):
        field, learner = make(FieldParams(td_rule=rule, epsilon_start=1.0, epsilon_min=1.0), seed=5)
        learner.start(S0)
        for _ in range(50):
            learner.step(0.0, S1)
        targets[rule] = [q for _, _, q in field.learned]
    assert targets["q_learning"] != targets["sarsa"]


def test_terminal_target_is_the_terminal_value():
    """finish(1) teaches Q toward 1 and finish(0) toward 0, with no bootstrap."""
    for value in (1.0, 0.0):
        field, learner = make(FieldParams(epsilon_start=0.0, eta=0.5))
        a = learner.start(S0)
        learner.finish(value)
        q_sa = [0.4, 0.6, 0.5][a]
        assert field.learned[-1][2] == pytest.approx(q_sa + 0.5 * (value - q_sa) * (1 - q_sa))


def test_q_learning_bootstrap_respects_the_mask():
    """max_a' Q(s', a') runs over valid actions only: with action 1 masked, the max is 0.3, not 0.9."""
    field, learner = make(FieldParams(epsilon_start=0.0))
    a0 = learner.start(S0)
    learner.step(0.0, S1, np.array([True, False, True]))
    q_sa = [0.4, 0.6, 0.5][a0]
    assert field.learned[0][2] == pytest.approx(q_sa + 0.5 * (0.9 * 0.3 - q_sa) * (1 - q_sa))


def test_epsilon_schedule():
    """epsilon starts at 0.5, loses 0.0005 per trial, and never goes below 0.005."""
    _, learner = make(FieldParams())
    assert learner.epsilon == 0.5
    for _ in range(10):
        learner.start(S0)
        learner.finish(0.0)
    assert learner.epsilon == pytest.approx(0.5 - 10 * 0.0005)
    for _ in range(2000):
        learner.finish(0.0)
    assert learner.epsilon == pytest.approx(0.005)


def test_eta_schedule_steps_and_floor():
    """eta 0.1 losing 0.01 a trial to a floor of 0.05: the TD steps of trials 0, 3 and 9 use 0.1, 0.07 and
    0.05, and a learner that skips to trial 3 (a late joiner) holds the same epsilon and eta."""
    params = FieldParams(eta=0.1, eta_decay=0.01, eta_min=0.05, epsilon_start=0.0, epsilon_min=0.0)
    field, learner = make(params)
    seen = []
    for _ in range(10):
        learner.start(S0)
        seen.append(learner.eta)
        learner.finish(1.0)
    assert seen[0] == 0.1 and seen[3] == pytest.approx(0.07) and seen[9] == pytest.approx(0.05)
    # finish(1) from Q(S0, best) = 0.6: the bounded step 0.6 + eta * 0.4 * 0.4 with that trial's eta
    assert [q for *_, q in field.learned][:4] == pytest.approx([0.6 + e * 0.16 for e in seen[:4]])
    _, joiner = make(params)
    joiner.skip_to(3)
    assert joiner.eta == pytest.approx(seen[3]) and joiner.epsilon == 0.0


def test_eta_schedule_in_saved_state_and_checked():
    """state() carries eta and load_state restores it; a state without eta (written before the schedule
    existed) continues at FieldParams.eta; an eta outside [0, 1] and an eta_min above eta are named errors."""
    params = FieldParams(eta=0.2, eta_decay=0.05, eta_min=0.1)
    _, learner = make(params)
    learner.finish(0.0)
    saved = learner.state()
    assert saved["eta"] == pytest.approx(0.15)
    _, again = make(params)
    again.load_state(saved)
    assert again.eta == pytest.approx(0.15)
    again.load_state({k: v for k, v in saved.items() if k != "eta"})
    assert again.eta == 0.2
    with pytest.raises(ValueError, match="eta must lie in"):
        again.load_state({**saved, "eta": 1.5})
    with pytest.raises(ValueError, match="eta_min must be in"):
        FieldParams(eta=0.1, eta_min=0.2)
    assert "eta_decay" not in FieldParams().to_dict()  # at its default a record is written as before


def test_greedy_choice_breaks_ties_at_random_and_respects_mask():
    """With Q = (0.7, 0.7, 0.1) both maxima are chosen; a masked action is never chosen, even exploring."""
    _, greedy = make(FieldParams(epsilon_start=0.0), q0=(0.7, 0.7, 0.1))
    picks = {greedy.start(S0) for _ in range(200)}
    assert picks == {0, 1}
    _, explorer = make(FieldParams(epsilon_start=1.0), q0=(0.7, 0.7, 0.1))
    mask = np.array([False, True, True])
    picks = {explorer.start(S0, mask) for _ in range(200)}
    assert picks == {1, 2}
    with pytest.raises(ValueError, match="no valid action"):
        explorer.start(S0, np.zeros(3, bool))


def _reference_choice(q: np.ndarray, mask, epsilon: float, rng: np.random.Generator) -> int:
    """Epsilon-greedy written with numpy arrays, the straightforward way: the same draws in the same order."""
    valid = np.flatnonzero(mask) if mask is not None else np.arange(q.size)
    if rng.random() < epsilon:
        return int(valid[rng.integers(valid.size)])
    qv = q[valid]
    best = valid[qv == qv.max()]
    return int(best[0] if best.size == 1 else best[rng.integers(best.size)])


@pytest.mark.parametrize("n_actions", [5, 9, 125])
def test_choices_and_rng_stream_match_the_numpy_reference(n_actions):
    """Random Q vectors with ties and random masks: the learner picks what the reference picks and leaves its
    RNG in the same state, so seeded runs play the same trials."""
    data = np.random.default_rng(n_actions)
    states = [np.array([float(k)]) for k in range(40)]
    table = {s.tobytes(): data.integers(0, 4, n_actions) / 4.0 for s in states}  # many equal maxima
    table[states[1].tobytes()] = np.full(n_actions, 0.5)  # all equal, as in a new field
    masks = [None] + [data.random(n_actions) < 0.7 for _ in range(5)]
    masks = [m for m in masks if m is None or m.any()]
    learner = TDFalconLearner(TableField(table), n_actions, FieldParams(), np.random.default_rng(11))
    reference_rng = np.random.default_rng(11)
    for k in range(400):
        state, mask = states[k % len(states)], masks[k % len(masks)]
        if mask is not None and k % 2:
            mask = mask.astype(np.int8)
        learner.epsilon = (0.0, 0.3, 1.0)[k % 3]
        expected = _reference_choice(table[state.tobytes()], mask, learner.epsilon, reference_rng)
        got = learner.start(state, mask) if k % 10 == 0 else learner.step(0.1, state, mask)
        assert got == expected
    assert learner.rng.bit_generator.state == reference_rng.bit_generator.state


def test_mask_of_the_wrong_shape_is_an_error():
    _, learner = make(FieldParams())
    with pytest.raises(ValueError, match=r"action mask has shape \(4,\), expected \(3,\)"):
        learner.start(S0, np.ones(4, bool))


def test_draw_below_equals_generator_integers_bit_for_bit():
    """The learner's bounded draw and numpy's Generator.integers give the same numbers and RNG states,
    interleaved with random() as the learner uses them."""
    from agent_node.learner import draw_below

    ours, numpys, sizes = np.random.default_rng(42), np.random.default_rng(42), np.random.default_rng(7)
    for k in range(20_000):
        n = int(sizes.integers(1, 130)) if k % 4 else int(sizes.integers(1, 2**32 + 1))
        if k % 3 == 0:
            assert ours.random() == numpys.random()
        assert draw_below(ours, n) == int(numpys.integers(n))
    assert ours.bit_generator.state == numpys.bit_generator.state
