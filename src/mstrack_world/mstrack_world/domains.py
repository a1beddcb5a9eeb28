"""Choosing a ROS domain id that no other DDS participant on this machine is using.

Fast DDS (RTPS default port mapping) binds every participant of domain D to UDP ports in
[7400 + 250 D, 7400 + 250 (D + 1)); a domain with no bound port in that range has nobody
on this machine, so two runs that each pick a free one never hear each other.
"""

from __future__ import annotations

from pathlib import Path

PORT_BASE = 7400
DOMAIN_GAIN = 250
FIRST_DOMAIN, LAST_DOMAIN = (
    1,
    100,
)  # 0 is everybody's default; above ~101 ports collide with ephemeral ones


def bound_udp_ports() -> set[int]:
    """Local UDP ports bound on this machine (IPv4 and IPv6)."""
    ports: set[int] = set()
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) > 1 and ":" in fields[1]:
                ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


def domain_in_use(domain: int, ports: set[int] | None = None) -> bool:
    """Whether any participant on this machine holds a port of `domain`."""
    used = bound_udp_ports() if ports is None else ports
    lo = PORT_BASE + DOMAIN_GAIN * domain
    return any(lo <= p < lo + DOMAIN_GAIN for p in used)


def free_domain_id(seed: int) -> int:
    """A domain in [1, 100] that nobody on this machine uses, searched from one derived
    from `seed` (e.g. a process id); the seed's own domain if all are taken."""
    ports = bound_udp_ports()
    span = LAST_DOMAIN - FIRST_DOMAIN + 1
    start = seed % span
    for offset in range(span):
        domain = FIRST_DOMAIN + (start + offset) % span
        if not domain_in_use(domain, ports):
            return domain
    return FIRST_DOMAIN + start
