"""Simulated hosts on one machine: `Hosts(k)` creates k network namespaces `falconet-<hex>`, each joined to this
one by a veth pair on a private /30 of one free 10.203.x.0/24 (host end .4j+1 here, other end .4j+2 in the
namespace, which routes the whole /24 through its host end), and removes them all again on close, at exit,
and when SIGINT or SIGTERM stop the process. Processes started with `Host.exec_prefix` reach this side only
over their veth, as from another machine. Needs root (CAP_NET_ADMIN) and `ip` (iproute2); `HostsError` says
which is missing. How `falconet run --hosts K` uses them: docs/hosts.md.
"""

from __future__ import annotations

import atexit
import logging
import random
import secrets
import shutil
import subprocess
from dataclasses import dataclass
from types import TracebackType

log = logging.getLogger("falconet.hosts")

NET = "10.203"  # the namespaces' /30s lie in one 10.203.x.0/24 that no address or route here touches
MAX_HOSTS = 64  # /30s in one /24


class HostsError(RuntimeError):
    """The namespaces cannot be created (no `ip`, not root, no free subnet); the message says why."""


@dataclass(frozen=True)
class Host:
    """One simulated host: a namespace and its veth pair (`host_if` here at `host_ip`, `ns_if` in it at `ns_ip`)."""

    index: int
    ns: str
    host_if: str
    ns_if: str
    host_ip: str
    ns_ip: str

    def exec_prefix(self) -> list[str]:
        """The command prefix that runs a command inside this host's namespace."""
        return ["ip", "netns", "exec", self.ns]

    def to_dict(self) -> dict[str, str]:
        return {"namespace": self.ns, "veth": self.host_if, "host_ip": self.host_ip, "ns_ip": self.ns_ip}


def ip(*args: str) -> subprocess.CompletedProcess:
    """`ip ARGS` (iproute2), output captured."""
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


def free_subnet(attempts: int = 50) -> int:
    """x such that no address or route of this namespace lies in 10.203.x.0/24; HostsError if none is found."""
    used = ip("-4", "-o", "addr", "show").stdout + ip("-4", "route", "show", "table", "all").stdout
    for _ in range(attempts):
        x = random.randint(1, 254)
        if f"{NET}.{x}." not in used:
            return x
    raise HostsError(f"no free {NET}.x.0/24 subnet for the namespaces' veth pairs")


def unavailable() -> str | None:
    """Why no network namespace can be created here (no `ip`, not root, no CAP_NET_ADMIN), or None when one
    can: a namespace is created and deleted again to find out."""
    if shutil.which("ip") is None:
        return "`ip` (iproute2) is not installed"
    ns = f"falconet-{secrets.token_hex(3)}"
    r = ip("netns", "add", ns)
    if r.returncode != 0:
        return f"cannot create a network namespace (needs root or CAP_NET_ADMIN): {r.stderr.strip()}"
    ip("netns", "del", ns)
    return None


class Hosts:
    """`count` simulated hosts (1 <= count <= 64), created by `open` (or `with`), removed by `close`.

    `close` is idempotent and also runs at interpreter exit; a SIGINT or SIGTERM that ends the process goes
    through `close` too, since the launcher turns both into KeyboardInterrupt and `with` closes on it."""

    def __init__(self, count: int) -> None:
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= MAX_HOSTS:
            raise ValueError(f"--hosts must be an integer from 1 to {MAX_HOSTS}, got {count!r}")
        self.count = count
        self.hosts: list[Host] = []
        self._namespaces: list[str] = []  # created, to delete
        self._links: list[str] = []  # host ends created, to delete (each takes its peer with it)

    def open(self) -> Hosts:
        """Create the namespaces and veth pairs; HostsError naming the failing step (nothing is left behind)."""
        if shutil.which("ip") is None:
            raise HostsError("--hosts needs `ip` (iproute2) to create network namespaces; it is not installed")
        atexit.register(self.close)
        try:
            x = free_subnet()
            for j in range(self.count):
                self.hosts.append(self._make(j, x))
        except BaseException:
            self.close()
            raise
        log.info(
            "%d namespace(s) in %s.%d.0/24: %s",
            self.count,
            NET,
            x,
            ", ".join(f"{h.ns} ({h.ns_ip})" for h in self.hosts),
        )
        return self

    def _make(self, j: int, x: int) -> Host:
        tag = secrets.token_hex(3)
        ns, host_if, ns_if = f"falconet-{tag}", f"fh{tag}", f"fn{tag}"
        host_ip, ns_ip = f"{NET}.{x}.{4 * j + 1}", f"{NET}.{x}.{4 * j + 2}"
        self._run("netns", "add", ns, hint="needs root or CAP_NET_ADMIN")
        self._namespaces.append(ns)
        self._run("link", "add", host_if, "type", "veth", "peer", "name", ns_if)
        self._links.append(host_if)
        for cmd in (
            ["link", "set", ns_if, "netns", ns],
            ["addr", "add", f"{host_ip}/30", "dev", host_if],
            ["link", "set", host_if, "up"],
            ["-n", ns, "addr", "add", f"{ns_ip}/30", "dev", ns_if],
            ["-n", ns, "link", "set", ns_if, "up"],
            ["-n", ns, "link", "set", "lo", "up"],
            ["-n", ns, "route", "add", f"{NET}.{x}.0/24", "via", host_ip],
        ):
            self._run(*cmd)
        return Host(j, ns, host_if, ns_if, host_ip, ns_ip)

    @staticmethod
    def _run(*args: str, hint: str = "") -> None:
        r = ip(*args)
        if r.returncode != 0:
            raise HostsError(
                f"--hosts: `ip {' '.join(args)}` failed: {r.stderr.strip() or r.returncode}"
                + (f" ({hint})" if hint else "")
            )

    def set_link(self, index: int, up: bool) -> None:
        """Bring host `index`'s veth up or down (a partition of that host, as a cable pulled)."""
        self._run("link", "set", self.hosts[index].host_if, "up" if up else "down")

    def assign(self, agents: list[str]) -> dict[str, Host]:
        """Agents over the hosts round-robin: agent i to host i mod count."""
        return {agent: self.hosts[i % self.count] for i, agent in enumerate(agents)}

    def close(self) -> None:
        """Delete the veth pairs and namespaces created (idempotent); a failure is logged, not raised."""
        for host_if in reversed(self._links):
            r = ip("link", "del", host_if)  # removes both ends (the peer is in the namespace, if it got there)
            if r.returncode != 0 and "Cannot find device" not in r.stderr:
                log.warning("cannot delete veth %s: %s", host_if, r.stderr.strip())
        for ns in reversed(self._namespaces):
            r = ip("netns", "del", ns)
            if r.returncode != 0 and "No such file" not in r.stderr:
                log.warning("cannot delete network namespace %s: %s", ns, r.stderr.strip())
        self._links, self._namespaces = [], []
        atexit.unregister(self.close)

    def __enter__(self) -> Hosts:
        return self.open()

    def __exit__(self, *_exc: type[BaseException] | BaseException | TracebackType | None) -> None:
        self.close()


__all__ = ["Host", "Hosts", "HostsError", "free_subnet", "ip", "unavailable", "NET", "MAX_HOSTS"]
