"""A network namespace joined to the host by a veth pair: a second computer on an Ethernet cable, here.

The onboard runtime runs inside it as it would on a companion computer: its own loopback, its own ports (so
PX4's defaults, 14540 and 7502, never clash with anything on the host), and one point-to-point /30 link to
the host, where the simulator plays the flight controller and the LiDAR. Needs root (CAP_NET_ADMIN) and the
``ip`` tool from iproute2.

Everything created is named after the creating process (namespace ``lphil<pid>``, links ``lph<pid>h`` and
``lph<pid>n``), so ``cleanup_stale`` can remove
what a killed harness left behind without touching a live one's.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

_NS_PREFIX = "lphil"
_IF_PREFIX = "lph"
_STALE_NAME = re.compile(r"(?:lphil|lph)(\d+)[a-z]*")
# A private /16 carved into /30s, one per namespace: host side .1, namespace side .2.
_SUBNET_POOL = ipaddress.IPv4Network("10.213.0.0/16")
_IP_TIMEOUT_S = 10.0


class NetnsError(RuntimeError):
    """A namespace or link could not be created (no root, no iproute2, or the kernel refused)."""


def capability_problem() -> str | None:
    """Returns why a namespace cannot be made here, or None when it can (root and ``ip`` present)."""
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_NET_ADMIN)"
    if shutil.which("ip") is None:
        return "the 'ip' tool (iproute2) is not installed"
    return None


def _ip(*args: str, netns: str | None = None, check: bool = True) -> subprocess.CompletedProcess[str]:
    cmd = ["ip", *(["-n", netns] if netns else []), *args]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=_IP_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise NetnsError(f"{' '.join(cmd)}: {exc}") from exc
    if check and proc.returncode != 0:
        raise NetnsError(f"{' '.join(cmd)} failed: {proc.stderr.strip() or proc.returncode}")
    return proc


def _used_ipv4_networks() -> list[ipaddress.IPv4Network]:
    out = _ip("-4", "-o", "addr", "show").stdout
    nets = []
    for m in re.finditer(r"inet (\d+\.\d+\.\d+\.\d+/\d+)", out):
        nets.append(ipaddress.IPv4Interface(m.group(1)).network)
    return nets


def _free_subnet() -> ipaddress.IPv4Network:
    used = _used_ipv4_networks()
    for net in _SUBNET_POOL.subnets(new_prefix=30):
        if not any(net.overlaps(u) for u in used):
            return net
    raise NetnsError(f"no free /30 left in {_SUBNET_POOL}")


@dataclass(frozen=True)
class NetnsInfo:
    """What a namespace is called and how it is addressed (for logs and reports)."""

    name: str
    host_if: str
    ns_if: str
    host_ip: str
    ns_ip: str


class VethNamespace:
    """Creates the namespace and the veth pair on ``__enter__`` and removes both on ``__exit__``/``close``.

    Args:
        tag: distinguishes several namespaces of one process (a short alphanumeric string).

    Raises:
        NetnsError: on enter, when the capability is missing or a step fails (whatever was made is undone).
    """

    def __init__(self, tag: str = "") -> None:
        # Letters only, so the pid stays readable from the name (cleanup_stale).
        if not re.fullmatch(r"[a-z]{0,3}", tag):
            raise ValueError(f"tag must be up to 3 lowercase letters, got {tag!r}")
        pid = os.getpid()
        self.name = f"{_NS_PREFIX}{pid}{tag}"
        # Interface names have at most 15 characters (IFNAMSIZ - 1): 3 + 7 pid digits + 3 + 1 fit.
        self.host_if = f"{_IF_PREFIX}{pid}{tag}h"
        self.ns_if = f"{_IF_PREFIX}{pid}{tag}n"
        self.host_ip = ""
        self.ns_ip = ""
        self._created = False

    @property
    def info(self) -> NetnsInfo:
        """Names and addresses."""
        return NetnsInfo(self.name, self.host_if, self.ns_if, self.host_ip, self.ns_ip)

    def __enter__(self) -> VethNamespace:
        problem = capability_problem()
        if problem:
            raise NetnsError(problem)
        net = _free_subnet()
        host, ns = list(net.hosts())[:2]
        self.host_ip, self.ns_ip = str(host), str(ns)
        plen = str(net.prefixlen)
        try:
            _ip("netns", "add", self.name)
            self._created = True
            _ip("link", "add", self.host_if, "type", "veth", "peer", "name", self.ns_if)
            _ip("link", "set", self.ns_if, "netns", self.name)
            _ip("addr", "add", f"{self.host_ip}/{plen}", "dev", self.host_if)
            _ip("link", "set", self.host_if, "up")
            _ip("addr", "add", f"{self.ns_ip}/{plen}", "dev", self.ns_if, netns=self.name)
            _ip("link", "set", self.ns_if, "up", netns=self.name)
            _ip("link", "set", "lo", "up", netns=self.name)
        except BaseException:  # a failed step or a Ctrl-C half-way: undo what was made
            self.close()
            raise
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def exec_prefix(self) -> list[str]:
        """Returns the prefix that runs a command inside the namespace (``ip netns exec NAME``)."""
        return ["ip", "netns", "exec", self.name]

    def host_if_bytes(self) -> tuple[int, int]:
        """Returns (received, sent) bytes of the host side of the veth: what crossed the cable."""
        stats = Path("/sys/class/net") / self.host_if / "statistics"
        try:
            return int((stats / "rx_bytes").read_text()), int((stats / "tx_bytes").read_text())
        except OSError:
            return 0, 0

    def close(self) -> None:
        """Deletes the namespace (its veth end goes with it, and the host end with that); idempotent."""
        if not self._created:
            return
        self._created = False
        _ip("netns", "del", self.name, check=False)
        # The kernel removes the host end with its peer; delete it explicitly if a half-made pair remains.
        if Path("/sys/class/net", self.host_if).exists():
            _ip("link", "del", self.host_if, check=False)


def namespace_exists(name: str) -> bool:
    """True when ``ip netns list`` shows ``name``."""
    out = _ip("netns", "list", check=False).stdout
    return any(line.split()[0] == name for line in out.splitlines() if line.strip())


def link_exists(ifname: str) -> bool:
    """True when the host has a network interface called ``ifname``."""
    return Path("/sys/class/net", ifname).exists()


def cleanup_stale() -> list[str]:
    """Removes namespaces and links of this module whose creating process is gone; returns what it removed."""
    removed: list[str] = []
    names = [
        line.split()[0] for line in _ip("netns", "list", check=False).stdout.splitlines() if line.strip()
    ]
    links = [p.name for p in Path("/sys/class/net").iterdir()] if Path("/sys/class/net").exists() else []
    for name in [*names, *links]:
        m = _STALE_NAME.fullmatch(name)
        if m is None or _pid_alive(int(m.group(1))):
            continue
        if name in names:
            _ip("netns", "del", name, check=False)
        elif link_exists(name):
            _ip("link", "del", name, check=False)
        removed.append(name)
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def processes_in(name: str) -> list[int]:
    """Returns the pids of processes still running inside namespace ``name``."""
    with contextlib.suppress(NetnsError):
        out = _ip("netns", "pids", name, check=False).stdout
        return [int(p) for p in out.split() if p.isdigit()]
    return []
