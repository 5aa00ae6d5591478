"""RunConfig: what one `falconet run` does, validated before anything starts; and the KEY=VALUE grammar of
`--param` and `--option`, which parses each value as the declared type of its key (a FieldParams field, a
keyword argument of the domain's world): `rho=0.2,0.2,0.9` is a triple of floats, `n_mines=15` an int,
`sheep_model=nearest` a str (docs/cli.md).

Per-domain default learning parameters (DOMAIN_PARAMS) and world options (DOMAIN_OPTIONS) live here, per
sensing where one differs, with the named groups of them a run can ask for (PRESETS, `--preset`): they were
chosen by measurement (docs/tuning.md), and every run writes the values it used into summary.json.
"""

from __future__ import annotations

import dataclasses
import inspect
import types
from dataclasses import dataclass, field
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

from policy_store.params import FieldParams
from wire.cli import DEFAULTS

MODES = ("inprocess", "distributed")
SHARINGS = ("shared", "individual")
SENSINGS = ("nam", "cat", "joint")
SENSING_OPTION = "team"  # the keyword of the herding world that takes the sensing choice

# Herding, the exact table: vigilance 1 when learning, and on state and action when predicting, with overwriting
# only within the same action: one node per visited (state, action) with its exact value. A TD learning rate of
# 0.2 keeps the learnt policy; an initial Q of 0.2 (little optimism about untried pairs) lets CAT's fine-grained
# states learn. Every key the generalising setting changes is here, so that this table restores it whole.
HERDING_EXACT_TABLE: dict[str, Any] = {
    "rho": (1.0, 1.0, 1.0),
    "rho_predict": (1.0, 1.0, 0.0),
    "overwrite": "state_action",
    "reward_scale": 0.1,
    "alpha": (0.5, 0.5, 0.5),
    "readout": "midpoint",
    "eta": 0.2,
    "eta_decay": 0.0,
    "eta_min": 0.0,
    "initial_q": 0.2,
    "value_learning": "widen",
    "epsilon_min": 0.005,
}
# Herding, the generalising field (V2 of docs/tuning.md, "exploration that lets a stuck field leave"): state
# vigilance 0.85 with reward vigilance 0, nodes that move toward the value they learn, a slower TD rate and an
# exploration floor of 0.02 that lets a field stuck on holding the sheep leave it.
HERDING_GENERALISING: dict[str, Any] = {
    "rho": (0.85, 1.0, 0.0),
    "rho_predict": (0.85, 1.0, 0.0),
    "value_learning": "move",
    "eta": 0.1,
    "epsilon_min": 0.02,
}

DOMAIN_PARAMS: dict[str, dict[str, Any]] = {
    # A reward vigilance of 0.9: with 0.5 the field stays too coarse to separate good moves from bad ones.
    "minefield": {"rho": (0.2, 0.2, 0.9), "alpha": (0.5, 0.5, 0.5), "readout": "midpoint"},
    # Rewards scaled by about 1 - g, so that the per-step distance reward cannot saturate the bounded Q; SARSA
    # with a fast epsilon decay.
    "traffic": {
        "rho": (0.2, 0.2, 0.9),
        "alpha": (0.5, 0.5, 0.5),
        "readout": "midpoint",
        "reward_scale": 0.1,
        "td_rule": "sarsa",
        "epsilon_decay": 0.006,
    },
    # Each herding team learns at its own setting (docs/tuning.md). NAM: a TD rate that settles, 0.1 down to
    # 0.05 at trial 2,500, so the merged values stop swinging once learnt ("a TD rate that settles"), and an
    # exploration floor of 0.03, with which a field stuck on holding the sheep leaves it (E3). CAT: a finer state
    # vigilance, 0.9, and the exploration floor of the exact table, 0.005 ("CAT at its own setting"): its richer
    # state merged at 0.85 shares one value over states that need different moves, and collapses or sticks on a
    # third of the seeds.
    # Joint: an untried joint action reads 0.1, above the values far from the sheep and below those near it, so
    # the greedy team tries new joint moves where it gets nowhere and keeps what brings it close (0.2 tries
    # untried moves everywhere: a random walk; "the joint team with progress reward, optimism, vigilance and
    # horizon").
    "herding": {**HERDING_EXACT_TABLE, **HERDING_GENERALISING},
    "herding:nam": {"eta_decay": 2e-5, "eta_min": 0.05, "epsilon_min": 0.03},
    "herding:cat": {"rho": (0.9, 1.0, 0.0), "rho_predict": (0.9, 1.0, 0.0), "epsilon_min": 0.005},
    "herding:joint": {"initial_q": 0.1},
}
"""Per domain, and per DOMAIN:SENSING where one sensing differs (merged over the domain's; domain_defaults)."""

DOMAIN_OPTIONS: dict[str, dict[str, Any]] = {
    # The encircling sheep in ego frames, the team part of the state weighed 0.25 (docs/worlds.md): a game that
    # needs the team. The world's own constructor keeps the fleeing sheep (its documented PettingZoo keywords).
    "herding": {"sheep_model": "encircle", "frame": "ego", "team_weight": 0.25},
    "herding:joint": {"team_weight": 1.0},  # the joint state has no team part: the world takes 1 only
}
"""The world options of runs (under the user's --option), per domain and per DOMAIN:SENSING as DOMAIN_PARAMS."""

PRESETS: dict[str, dict[str, dict[str, dict[str, Any]]]] = {
    # preset -> domain -> {"options": world options, "params": FieldParams values}, over the defaults and under
    # the user's --option/--param (docs/cli.md, "Presets").
    "exact-table": {"herding": {"params": HERDING_EXACT_TABLE}},
    "flee": {"herding": {"options": {"sheep_model": "flee", "frame": "world", "team_weight": 1.0}}},
}


def domain_defaults(table: dict[str, dict[str, Any]], domain: str, sensing: str) -> dict[str, Any]:
    """A domain's defaults from DOMAIN_PARAMS or DOMAIN_OPTIONS: its own entry, then its DOMAIN:SENSING one."""
    return {**table.get(domain, {}), **table.get(f"{domain}:{sensing}", {})}


def check_preset(name: str) -> None:
    """A ValueError unless `name` is one of PRESETS."""
    if name not in PRESETS:
        raise ValueError(f"--preset: unknown preset {name!r}; choose from {', '.join(sorted(PRESETS))}")


def preset_settings(names: list[str] | tuple[str, ...], domain: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The world options and FieldParams values the PRESETS `names` set for `domain` (later names win); a
    ValueError names an unknown preset or one that says nothing of `domain`."""
    options: dict[str, Any] = {}
    params: dict[str, Any] = {}
    for name in names:
        check_preset(name)
        if domain not in PRESETS[name]:
            raise ValueError(f"--preset {name}: a preset of {', '.join(sorted(PRESETS[name]))}, not of {domain}")
        options.update(PRESETS[name][domain].get("options", {}))
        params.update(PRESETS[name][domain].get("params", {}))
    return options, params


@dataclass
class RunConfig:
    """One run: a domain, how many trials and seeds, and how agents map onto fields."""

    domain: str
    trials: int = DEFAULTS.trials
    seeds: int = 1
    first_seed: int = 0
    mode: str = "inprocess"
    sharing: str = "shared"
    sensing: str = "nam"
    """Herding: the agents' sensing, `nam` (nearest agents), `cat` (centre of the team) or `joint` (one agent
    choosing every shepherd's move); the CLI spells it `--sensing` or `--team`."""
    out: str = "results/run"
    workers: int = 1
    record: int = 0
    """Record every `record`-th trial (and the last) as a replay under out/replays/; 0 records none."""
    domain_options: dict[str, Any] = field(default_factory=dict)
    """The world options given (--option, and those of --preset), over DOMAIN_OPTIONS."""
    param_overrides: dict[str, Any] = field(default_factory=dict)
    """The FieldParams values given (--param, and those of --preset), over DOMAIN_PARAMS."""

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
        for name, allowed in (("mode", MODES), ("sharing", SHARINGS), ("sensing", SENSINGS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"--{name} must be one of {', '.join(allowed)}; got {getattr(self, name)!r}")
        _ = self.params  # validate the learning parameters now, not inside a worker

    @property
    def params(self) -> FieldParams:
        """The domain's (and sensing's) defaults with the user's overrides applied."""
        defaults = domain_defaults(DOMAIN_PARAMS, self.domain, self.sensing)
        return FieldParams().replace(**{**defaults, **self.param_overrides})

    @property
    def world_options(self) -> dict[str, Any]:
        """Keyword arguments of the world: DOMAIN_OPTIONS with the domain options given over them, plus the
        sensing choice for the domain that takes one."""
        from world_server.domains import DOMAINS

        options = {**domain_defaults(DOMAIN_OPTIONS, self.domain, self.sensing), **self.domain_options}
        if hasattr(DOMAINS[self.domain], "teams"):
            return {**options, SENSING_OPTION: self.sensing}
        return options

    def records(self, trial: int) -> bool:
        """Whether trial `trial` (from 1) is recorded."""
        return self.record > 0 and (trial % self.record == 0 or trial == self.trials)

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.seeds))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def info(self) -> dict[str, Any]:
        """What a run's summary.json records of its configuration: the fields, the merged FieldParams
        (`params`) and the merged world options (`world_options`)."""
        return {**self.to_dict(), "params": self.params.to_dict(), "world_options": self.world_options}


def parse_param(text: str) -> tuple[str, Any]:
    """One `--param KEY=VALUE`: VALUE parsed as the type of the FieldParams field KEY (module docstring)."""
    key, raw = _split("--param", text)
    known = get_type_hints(FieldParams)
    if key not in known:
        raise ValueError(f"--param: unknown parameter {key!r}; known: {', '.join(sorted(known))}")
    return key, parse_value(raw, known[key], f"--param {key}")


def option_types(domain: str) -> dict[str, Any]:
    """The options of a domain's world and their types: its constructor's keyword arguments, without
    render_mode and, for herding, `team` (the sensing choice: RunConfig.sensing)."""
    from world_server.domains import DOMAINS

    if domain not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}; choose one of {sorted(DOMAINS)}")
    cls = DOMAINS[domain]
    init = vars(cls)["__init__"]
    hints = get_type_hints(init)
    skip = {"self", "render_mode", *((SENSING_OPTION,) if hasattr(cls, "teams") else ())}
    return {
        name: hints.get(name, Any)
        for name, p in inspect.signature(init).parameters.items()
        if name not in skip and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    }


def parse_option(domain: str, text: str) -> tuple[str, Any]:
    """One `--option KEY=VALUE` of `domain`: VALUE parsed as the type of the world's keyword KEY."""
    key, raw = _split("--option", text)
    known = option_types(domain)
    if key not in known:
        hint = " (the sensing choice is --sensing)" if key == SENSING_OPTION else ""
        raise ValueError(f"--option: {domain} has no option {key!r}{hint}; known: {', '.join(sorted(known)) or 'none'}")
    return key, parse_value(raw, known[key], f"--option {key}")


def _split(flag: str, text: str) -> tuple[str, str]:
    if "=" not in text:
        raise ValueError(f"{flag} takes KEY=VALUE, got {text!r}")
    key, raw = (part.strip() for part in text.split("=", 1))
    if not key:
        raise ValueError(f"{flag} takes KEY=VALUE, got {text!r} (no KEY)")
    return key, raw


def parse_value(raw: str, kind: Any, what: str) -> Any:
    """`raw` as a value of the type `kind` (int, float, bool, str, a Literal, a tuple, an Optional of one);
    ValueError naming `what` and the expected type when it is not one."""
    try:
        return _convert(raw, kind)
    except ValueError:
        raise ValueError(f"{what}: expected {type_name(kind)}, got {raw!r}") from None


def _convert(raw: str, kind: Any) -> Any:
    origin, args = get_origin(kind), get_args(kind)
    if origin in (Union, types.UnionType):
        if type(None) in args and raw.lower() in ("none", "null"):
            return None
        for arg in args:
            if arg is not type(None):
                try:
                    return _convert(raw, arg)
                except ValueError:
                    pass
        raise ValueError(raw)
    if origin is Literal:
        if raw in args:
            return raw
        raise ValueError(raw)
    if origin is tuple:
        parts = [part.strip() for part in raw.split(",")]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(part, args[0]) for part in parts)
        if len(parts) != len(args):
            raise ValueError(raw)
        return tuple(_convert(part, arg) for part, arg in zip(parts, args))
    if kind is bool:
        if raw.lower() in ("true", "false"):
            return raw.lower() == "true"
        raise ValueError(raw)
    if kind is int:
        return int(raw)
    if kind is float:
        return float(raw)
    if kind is str:
        return raw
    return _sniff(raw)


def _sniff(raw: str) -> Any:
    """A value of a key whose type is not declared: a comma-separated tuple, true/false, an int, a float, or a
    string."""
    if "," in raw:
        return tuple(_sniff(part.strip()) for part in raw.split(","))
    if raw.lower() in ("true", "false"):
        return raw.lower() == "true"
    for number in (int, float):
        try:
            return number(raw)
        except ValueError:
            pass
    return raw


_EXAMPLES: dict[Any, str] = {float: "0.5", int: "1", str: "a"}


def type_name(kind: Any) -> str:
    """How an error message names the type `kind`."""
    origin, args = get_origin(kind), get_args(kind)
    if origin in (Union, types.UnionType):
        names = [type_name(a) for a in args if a is not type(None)]
        return " or ".join(names + (["none"] if type(None) in args else []))
    if origin is Literal:
        return "one of " + ", ".join(str(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"comma-separated {type_name(args[0])}s"
        if len(set(args)) == 1:
            example = ",".join([_EXAMPLES.get(args[0], "x")] * len(args))
            return f"{len(args)} comma-separated {type_name(args[0])}s (e.g. {example})"
        return "comma-separated " + ", ".join(type_name(a) for a in args)
    if kind is bool:
        return "true or false"
    return getattr(kind, "__name__", str(kind))
