"""Key expressions: every key a falconet process uses, built from the run name in one place.

Layout (all under ``falconet/<run>/``):

=============================  ===========================  ==============================================
key                            who writes -> who reads      what
=============================  ===========================  ==============================================
``obs/<agent>``                world -> agent (put)         observation of one step (codec.Obs)
``act/<agent>``                agent -> world (put)         action of one step, or the done ack (codec.Act)
``store/predict/<agent>``      agent -> store (get)         Q of every action (codec.PredictRequest/Reply)
``store/learn/<agent>``        agent -> store (put, BLOCK)  one learning presentation (codec.Learn)
``store/info/<agent>``         any -> store (get)           the agent's field and FieldParams (codec.Info)
``store/learns/<agent>``       agent -> store (put, BLOCK)  replica mode: numbered learns (codec.LearnBatch)
``store/snapshot/<agent>``     agent -> store (get)         replica mode: the field + its sequence (codec.Snapshot)
``store/delta/<field>``        store -> agents (put)        replica mode: node changes of a field (codec.Delta)
``store/stats``                any -> store (get)           node count per field (codec.Stats)
``world/trials``               world -> launcher (put)      one row per finished trial (codec.TrialRecord)
``control``                    world -> all (put)           end of the run (codec.Control)
``alive/store``                liveliness token             the store serves requests
``alive/world``                liveliness token             the world server runs
``alive/agent/<agent>``        liveliness token             the agent is ready for observations
=============================  ===========================  ==============================================

Every key that concerns one agent ends with the agent id (a field's deltas end with the field name), so a router ACL can restrict an agent to its own
keys. Run names and agent ids are one key chunk each: letters, digits, ``_ . -``, starting with a letter or
digit (no ``/``, no wildcards).
"""

from __future__ import annotations

import re

PREFIX = "falconet"

_CHUNK = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def check_name(what: str, value: object) -> str:
    """A run name, agent id or field name usable as one key chunk (and as a file name); else ValueError."""
    if not isinstance(value, str) or not _CHUNK.match(value) or len(value) > 200:
        raise ValueError(
            f"{what} must be 1-200 characters of letters, digits, '_', '.', '-' starting with a "
            f"letter or digit, got {value!r}"
        )
    return value


class Keys:
    """The key expressions of one run."""

    def __init__(self, run: str) -> None:
        self.run = check_name("run name", run)
        self.root = f"{PREFIX}/{run}"

    def _agent(self, section: str, agent: str) -> str:
        return f"{self.root}/{section}/{check_name('agent id', agent)}"

    # world <-> agents
    def obs(self, agent: str) -> str:
        return self._agent("obs", agent)

    def act(self, agent: str) -> str:
        return self._agent("act", agent)

    @property
    def act_all(self) -> str:
        return f"{self.root}/act/*"

    # agents -> store
    def predict(self, agent: str) -> str:
        return self._agent("store/predict", agent)

    def learn(self, agent: str) -> str:
        return self._agent("store/learn", agent)

    def info(self, agent: str) -> str:
        return self._agent("store/info", agent)

    def learns(self, agent: str) -> str:
        return self._agent("store/learns", agent)

    def snapshot(self, agent: str) -> str:
        return self._agent("store/snapshot", agent)

    def delta(self, field: str) -> str:
        return f"{self.root}/store/delta/{check_name('field name', field)}"

    @property
    def learns_all(self) -> str:
        return f"{self.root}/store/learns/*"

    @property
    def snapshot_all(self) -> str:
        return f"{self.root}/store/snapshot/*"

    @property
    def predict_all(self) -> str:
        return f"{self.root}/store/predict/*"

    @property
    def learn_all(self) -> str:
        return f"{self.root}/store/learn/*"

    @property
    def info_all(self) -> str:
        return f"{self.root}/store/info/*"

    @property
    def stats(self) -> str:
        return f"{self.root}/store/stats"

    # world -> launcher, everyone
    @property
    def trials(self) -> str:
        return f"{self.root}/world/trials"

    @property
    def control(self) -> str:
        return f"{self.root}/control"

    # liveliness tokens
    @property
    def alive_store(self) -> str:
        return f"{self.root}/alive/store"

    @property
    def alive_world(self) -> str:
        return f"{self.root}/alive/world"

    def alive_agent(self, agent: str) -> str:
        return self._agent("alive/agent", agent)

    @property
    def alive_agents(self) -> str:
        return f"{self.root}/alive/agent/*"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/**"

    def agent_of(self, key: str, section: str) -> str:
        """The agent id at the end of `key`, which must be `<root>/<section>/<agent>`; else ValueError."""
        head = f"{self.root}/{section}/"
        key = str(key)
        if not key.startswith(head):
            raise ValueError(f"key {key!r} is not under {head!r}")
        return check_name("agent id", key[len(head) :])


__all__ = ["Keys", "PREFIX", "check_name"]
