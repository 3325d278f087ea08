"""Loopback ports for test vehicles."""

from __future__ import annotations

import socket

__all__ = ["free_udp_port"]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 nobody is bound to right now (bind to 0, read it back)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
