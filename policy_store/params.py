"""FieldParams: every TD-FALCON parameter, validated (meanings, ranges and defaults: docs/model.md, section 5).

One record holds the network parameters (choice, vigilance, learning rate), the TD rule and the exploration
schedule, so that a run can write down exactly what it used and agents that share a field share one rule.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

Triple = tuple[float, float, float]

TD_RULES = ("q_learning", "sarsa")
READOUTS = ("lower", "midpoint")
OVERWRITES = ("state", "state_action")
VALUE_LEARNINGS = ("widen", "move")
DEFAULT_OMITTED = {"value_learning": "widen", "eta_decay": 0.0, "eta_min": 0.0}
"""Keys that to_dict() leaves out while they hold this default: they were added after fields, checkpoints and
run summaries were first written, so a record at the default is written as before (the same run identity for
a resumed run, the same bytes for a snapshot) and a record without the key reads as the default."""


@dataclass(frozen=True)
class FieldParams:
    """Parameters of one TD-FALCON field and of the learners that use it.

    Per-channel triples are ordered (state, action, reward). All values are plain floats in the ranges given.
    The defaults are the parameter set of the 2008 minefield simulator released with the TD-FALCON papers.
    """

    alpha: Triple = (0.1, 0.1, 0.1)
    """Choice parameter per channel, > 0."""
    gamma: Triple = (1.0, 1.0, 0.0)
    """Contribution of each channel to the choice, >= 0. Prediction always uses gamma_R = 0."""
    beta: float = 1.0
    """Template learning rate in (0, 1]; 1 is fast learning."""
    rho: Triple = (0.2, 0.2, 0.5)
    """Learning vigilance per channel, in [0, 1]."""
    rho_predict: Triple = (0.0, 0.0, 0.0)
    """Prediction vigilance per channel, in [0, 1]. All zeros (the default) takes the one-pass fast path."""
    psi: float = 0.001
    """Match-tracking step added to the state match on reset, in [0, 1)."""
    overwrite: Literal["state", "state_action"] = "state"
    """When a failing winner is overwritten: its state match is exactly 1 ('state', plain TD-FALCON), or its
    state and action matches both are ('state_action': a node is never overwritten with another action)."""
    initial_q: float = 0.5
    """Value read from the uncommitted node, in [0, 1]."""
    readout: Literal["lower", "midpoint"] = "lower"
    """Value readout of a node: 'lower' is w_R[0]; 'midpoint' is (w_R[0] + 1 - w_R[1]) / 2."""
    value_learning: Literal["widen", "move"] = "widen"
    """How a resonating node's reward template learns the new value x_R = (q, 1 - q): 'widen' (plain fuzzy ART,
    w_R <- (1 - beta) w_R + beta (x_R ^ w_R): the value box only grows to cover q) or 'move'
    (w_R <- (1 - beta) w_R + beta x_R: the node's value moves to q, with beta 1 it becomes q), so a node that
    covers several states tracks the TD value as it changes (docs/model.md, section 1.7)."""
    direct_rho: Triple = (0.25, 0.1, 0.5)
    """Vigilance of direct code access."""
    direct_alpha: float = 0.001
    """Choice parameter (all channels) of direct code access, > 0."""
    eta: float = 0.5
    """TD learning rate of the first trial, in (0, 1]."""
    eta_decay: float = 0.0
    """Amount subtracted from the TD learning rate after each trial, >= 0 (0: a constant rate)."""
    eta_min: float = 0.0
    """Floor of the TD learning rate, in [0, eta]."""
    discount: float = 0.9
    """TD discount factor g, in [0, 1]."""
    reward_scale: float = 1.0
    """Factor on every non-terminal reward in the TD target, in [0, 1]. A per-step reward r kept up forever is
    worth r / (1 - g); scaling by about (1 - g) keeps such returns below the terminal success value 1, so a
    bounded Q does not saturate (1 is plain TD-FALCON; docs/model.md, section 2.3)."""
    td_rule: Literal["q_learning", "sarsa"] = "q_learning"
    """Bootstrap with max_a' Q(s', a') ('q_learning') or with Q of the next chosen action ('sarsa')."""
    bounded: bool = True
    """Bounded rule Q + eta*delta*(1-Q) (True) or Q + eta*delta (False); both are clipped to [0, 1]."""
    epsilon_start: float = 0.5
    """Exploration rate of the first trial, in [0, 1]."""
    epsilon_decay: float = 0.0005
    """Amount subtracted from epsilon after each trial, >= 0."""
    epsilon_min: float = 0.005
    """Floor of epsilon, in [0, 1]."""

    def __post_init__(self) -> None:
        for name in ("alpha", "gamma", "rho", "rho_predict", "direct_rho"):
            value = getattr(self, name)
            if not (isinstance(value, (tuple, list)) and len(value) == 3):
                raise ValueError(f"FieldParams.{name} must be a (state, action, reward) triple, got {value!r}")
            object.__setattr__(self, name, tuple(_real(f"{name}[{i}]", v) for i, v in enumerate(value)))
        for name in (
            "beta",
            "psi",
            "initial_q",
            "direct_alpha",
            "eta",
            "eta_decay",
            "eta_min",
            "discount",
            "reward_scale",
            "epsilon_start",
            "epsilon_decay",
            "epsilon_min",
        ):
            object.__setattr__(self, name, _real(name, getattr(self, name)))
        _check(all(a > 0 for a in self.alpha), "alpha", self.alpha, "every entry > 0")
        _check(
            all(g >= 0 for g in self.gamma) and sum(self.gamma[:2]) > 0,
            "gamma",
            self.gamma,
            "entries >= 0 with gamma_S + gamma_A > 0",
        )
        for name in ("rho", "rho_predict", "direct_rho"):
            _check(all(0 <= r <= 1 for r in getattr(self, name)), name, getattr(self, name), "entries in [0, 1]")
        _check(0 < self.beta <= 1, "beta", self.beta, "in (0, 1]")
        _check(0 <= self.psi < 1, "psi", self.psi, "in [0, 1)")
        _check(0 <= self.initial_q <= 1, "initial_q", self.initial_q, "in [0, 1]")
        _check(self.readout in READOUTS, "readout", self.readout, f"one of {READOUTS}")
        _check(self.overwrite in OVERWRITES, "overwrite", self.overwrite, f"one of {OVERWRITES}")
        _check(
            self.value_learning in VALUE_LEARNINGS, "value_learning", self.value_learning, f"one of {VALUE_LEARNINGS}"
        )
        _check(self.direct_alpha > 0, "direct_alpha", self.direct_alpha, "> 0")
        _check(0 < self.eta <= 1, "eta", self.eta, "in (0, 1]")
        _check(self.eta_decay >= 0, "eta_decay", self.eta_decay, ">= 0")
        _check(0 <= self.eta_min <= self.eta, "eta_min", self.eta_min, f"in [0, eta] (eta {self.eta!r})")
        _check(0 <= self.discount <= 1, "discount", self.discount, "in [0, 1]")
        _check(0 <= self.reward_scale <= 1, "reward_scale", self.reward_scale, "in [0, 1]")
        _check(self.td_rule in TD_RULES, "td_rule", self.td_rule, f"one of {TD_RULES}")
        _check(isinstance(self.bounded, bool), "bounded", self.bounded, "a bool")
        _check(0 <= self.epsilon_start <= 1, "epsilon_start", self.epsilon_start, "in [0, 1]")
        _check(self.epsilon_decay >= 0, "epsilon_decay", self.epsilon_decay, ">= 0")
        _check(0 <= self.epsilon_min <= 1, "epsilon_min", self.epsilon_min, "in [0, 1]")

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (lists for triples), for JSON and msgpack; a key of DEFAULT_OMITTED at its default is
        left out."""
        return {
            k: list(v) if isinstance(v, tuple) else v
            for k, v in asdict(self).items()
            if not (k in DEFAULT_OMITTED and v == DEFAULT_OMITTED[k])
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FieldParams:
        """Inverse of to_dict; unknown keys are an error naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown FieldParams key(s): {', '.join(unknown)}")
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)

    def replace(self, **changes: Any) -> FieldParams:
        """A copy with some values changed (validated like the constructor)."""
        data = self.to_dict()
        data.update(changes)
        return FieldParams.from_dict(data)


def _real(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"FieldParams.{name} must be a finite number, got {value!r}")
    return float(value)


def _check(ok: bool, name: str, value: Any, rule: str) -> None:
    if not ok:
        raise ValueError(f"FieldParams.{name} must be {rule}, got {value!r}")


__all__ = ["FieldParams", "TD_RULES", "READOUTS", "OVERWRITES", "VALUE_LEARNINGS"]
