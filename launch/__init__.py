"""falconet's launcher and Python API: `RunConfig` and `run(config) -> RunResult` (launch.api), with the
pieces a notebook uses directly, CognitiveField, FieldParams, TDFalconLearner and the worlds (docs/api.md). The names load
on first use, so that importing a submodule (the CLI) stays cheap."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from agent_node.learner import TDFalconLearner, agent_rng
    from launch.api import RunResult, run
    from launch.config import RunConfig
    from launch.distributed import DistributedOptions, RunFailed
    from policy_store.field import CognitiveField
    from policy_store.params import FieldParams
    from world_server.domains import DOMAINS, EchoWorld, HerdingWorld, MinefieldWorld, TrafficWorld, make

_WHERE = {
    "RunConfig": "launch.config",
    "run": "launch.api",
    "RunResult": "launch.api",
    "DistributedOptions": "launch.distributed",
    "RunFailed": "launch.distributed",
    "CognitiveField": "policy_store.field",
    "TDFalconLearner": "agent_node.learner",
    "agent_rng": "agent_node.learner",
    "FieldParams": "policy_store.params",
    "DOMAINS": "world_server.domains",
    "make": "world_server.domains",
    "MinefieldWorld": "world_server.domains",
    "HerdingWorld": "world_server.domains",
    "TrafficWorld": "world_server.domains",
    "EchoWorld": "world_server.domains",
}


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'launch' has no attribute {name!r}")
    return getattr(importlib.import_module(_WHERE[name]), name)


__all__ = [
    "DOMAINS",
    "CognitiveField",
    "DistributedOptions",
    "EchoWorld",
    "FieldParams",
    "HerdingWorld",
    "MinefieldWorld",
    "RunConfig",
    "RunFailed",
    "RunResult",
    "TDFalconLearner",
    "TrafficWorld",
    "agent_rng",
    "make",
    "run",
]
