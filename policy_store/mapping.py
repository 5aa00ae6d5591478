"""Policy mapping: which cognitive field each agent reads and writes (policy sharing; docs/model.md, section 4)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

SHARED_FIELD = "shared"


def policy_mapping(agents: Sequence[str], sharing: str | Mapping[str, Sequence[str]]) -> dict[str, str]:
    """Agent id -> field name.

    sharing: "shared" (every agent uses the field "shared"), "individual" (one field per agent, named after
    it), or explicit groups {field name: [agent ids]} that must cover every agent exactly once.
    """
    if sharing == "shared":
        return {a: SHARED_FIELD for a in agents}
    if sharing == "individual":
        return {a: a for a in agents}
    if isinstance(sharing, Mapping):
        mapping: dict[str, str] = {}
        for name, members in sharing.items():
            for agent in members:
                if agent in mapping:
                    raise ValueError(f"agent {agent!r} is in two groups: {mapping[agent]!r} and {name!r}")
                if agent not in agents:
                    raise ValueError(f"group {name!r} names unknown agent {agent!r}")
                mapping[agent] = name
        missing = [a for a in agents if a not in mapping]
        if missing:
            raise ValueError(f"agents in no group: {', '.join(missing)}")
        return mapping
    raise ValueError(f"sharing must be 'shared', 'individual' or a mapping of groups, got {sharing!r}")
