"""Choosing a free ROS domain id."""

import socket

from mstrack_world.domains import PORT_BASE, domain_in_use, free_domain_id


def test_a_domain_with_a_bound_port_is_in_use_and_skipped():
    """Bind a UDP port of the domain the seed would pick: the chooser moves on."""
    first = free_domain_id(seed=41)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", PORT_BASE + 250 * first + 11))
        assert domain_in_use(first)
        assert free_domain_id(seed=41) != first
    finally:
        sock.close()


def test_port_ranges_of_neighbouring_domains_do_not_overlap():
    """Port 7400 + 250 (D + 1) belongs to D + 1, not D."""
    ports = {PORT_BASE + 250 * 8}
    assert domain_in_use(8, ports) and not domain_in_use(7, ports)
