"""RunConfig: what one `falconet run` does, validated before anything starts.

Per-domain default learning parameters live here (DOMAIN_PARAMS): they were chosen by measurement (README,
"Defaults"), and every run writes the values it used into summary.json.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from policy_store.params import FieldParams

MODES = ("inprocess", "distributed")
SHARINGS = ("shared", "individual")
TEAMS = ("nam", "cat", "joint")

DOMAIN_PARAMS: dict[str, dict[str, Any]] = {
    # Chosen by `falconet sweep` on minefield (README "Defaults"): with the 2008 values (reward vigilance 0.5)
    # the field stays too coarse to separate good moves from bad ones.
    "minefield": {"rho": (0.2, 0.2, 0.9), "alpha": (0.5, 0.5, 0.5), "readout": "midpoint"},
    # Traffic: a sweep of reward vigilance 0.5 / 0.9 / 0.95 and alpha 0.1 / 0.5 found only these learning
    # (reward vigilance 0.5 learns nothing); rewards scaled by 1 - g (no saturation of the bounded Q by the
    # per-step distance reward). SARSA with epsilon at its floor after 83 trials, against Q-learning with the
    # floor after 500: about the same final success, every seed of both teams reaches 0.8, and the shared team
    # gets there at 0.64x the individual team's trials over ten seeds; README "Defaults".
    "traffic": {
        "rho": (0.2, 0.2, 0.9),
        "alpha": (0.5, 0.5, 0.5),
        "readout": "midpoint",
        "reward_scale": 0.1,
        "td_rule": "sarsa",
        "epsilon_decay": 0.006,
    },
    # Herding: vigilance 1 on every channel when learning and on state and action when predicting, and
    # overwriting only within the same action, keep one node per visited (state, action) with its exact value,
    # and an untried pair reads the optimistic initial Q. Rewards are scaled by 1 - g so that closeness paid
    # every step cannot saturate the bounded Q. The generalising settings above peak and collapse here, and a
    # prediction vigilance of 0.9 learns less steadily. A TD learning rate of 0.2 instead of 0.5 keeps the
    # learnt policy: with 0.5 it reached 0.8 and then fell back in two of five seeds. An initial Q of 0.2
    # instead of 0.5 (less optimism about untried pairs) is what lets CAT learn: its state distinguishes every
    # distance, and with 0.5 every new state sends the team to try all five moves (README "Herding
    # learnability").
    "herding": {
        "rho": (1.0, 1.0, 1.0),
        "rho_predict": (1.0, 1.0, 0.0),
        "overwrite": "state_action",
        "reward_scale": 0.1,
        "alpha": (0.5, 0.5, 0.5),
        "readout": "midpoint",
        "eta": 0.2,
        "initial_q": 0.2,
    },
}


@dataclass
class RunConfig:
    """One run: a domain, how many trials and seeds, and how agents map onto fields."""

    domain: str
    trials: int = 1000
    seeds: int = 1
    first_seed: int = 0
    mode: str = "inprocess"
    sharing: str = "shared"
    team: str = "nam"
    out: str = "results/run"
    workers: int = 1
    record: int = 0
    """Record every `record`-th trial (and the last) as a replay under out/replays/; 0 records none."""
    domain_options: dict[str, Any] = field(default_factory=dict)
    param_overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from world_server.domains import DOMAINS, make

        if self.domain not in DOMAINS:
            raise ValueError(f"unknown domain {self.domain!r}; choose one of {sorted(DOMAINS)}")
        make(self.domain, **self.world_options).close()  # bad domain options fail here, before any work
        for name in ("trials", "seeds", "workers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"--{name} must be a positive integer, got {value!r}")
        if isinstance(self.record, bool) or not isinstance(self.record, int) or self.record < 0:
            raise ValueError(f"--record must be an integer >= 0, got {self.record!r}")
        if self.first_seed < 0:
            raise ValueError(f"--first-seed must be >= 0, got {self.first_seed}")
        for name, allowed in (("mode", MODES), ("sharing", SHARINGS), ("team", TEAMS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"--{name} must be one of {', '.join(allowed)}; got {getattr(self, name)!r}")
        _ = self.params  # validate the learning parameters now, not inside a worker

    @property
    def params(self) -> FieldParams:
        """The domain defaults with the user's overrides applied."""
        return FieldParams().replace(**{**DOMAIN_PARAMS.get(self.domain, {}), **self.param_overrides})

    @property
    def world_options(self) -> dict[str, Any]:
        """Keyword arguments of the world: the domain options, plus the team for domains that take one."""
        from world_server.domains import DOMAINS

        if hasattr(DOMAINS[self.domain], "teams"):
            return {**self.domain_options, "team": self.team}
        return dict(self.domain_options)

    def records(self, trial: int) -> bool:
        """Whether trial `trial` (from 1) is recorded."""
        return self.record > 0 and (trial % self.record == 0 or trial == self.trials)

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.seeds))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def parse_param(text: str) -> tuple[str, Any]:
    """Parse one `--param KEY=VALUE`: VALUE is a number, a comma-separated triple, true/false, or a word."""
    if "=" not in text:
        raise ValueError(f"--param takes KEY=VALUE, got {text!r}")
    key, raw = (s.strip() for s in text.split("=", 1))
    known = {f.name for f in dataclasses.fields(FieldParams)}
    if key not in known:
        raise ValueError(f"--param: unknown parameter {key!r}; known: {', '.join(sorted(known))}")
    return key, _parse_value(raw)


def _parse_value(raw: str) -> Any:
    if "," in raw:
        return tuple(_parse_value(part.strip()) for part in raw.split(","))
    if raw.lower() in ("true", "false"):
        return raw.lower() == "true"
    try:
        return int(raw)
    except ValueError:
        pass
    try:
        return float(raw)
    except ValueError:
        return raw
