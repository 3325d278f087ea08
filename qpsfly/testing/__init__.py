"""Test tooling for qpsfly users: SITL vehicles on free ports, a fault-injecting relay.

* :class:`qpsfly.testing.sitl.SitlProcess` -- ``qpsfly sitl`` as a subprocess on its own
  loopback port and system id;
* :class:`qpsfly.testing.relay.LossyRelay` -- a seeded UDP relay that drops, duplicates and
  reorders datagrams;
* :func:`qpsfly.testing.net.free_udp_port`.
"""
