"""Who sent a message, and who a reply is for: UDP addresses carried on message objects.

MAVLink ids do not tell ground stations apart (every GCS defaults to 255/190), so the
endpoint stamps each parsed message with the UDP address it came from, and the vehicle's
parts stamp a reply with the address it is for; :meth:`sim.endpoint.MavlinkEndpoint.send`
then sends it there alone instead of to every output and peer. A message without a stamp
(built in a unit test, or periodic telemetry) has no address and goes to everyone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["Address", "Peer", "destination", "peer_of", "reply_to", "source_address",
           "stamp_source"]

Address = tuple[str, int]

_SOURCE_ATTR = "_qpsfly_source"
_DEST_ATTR = "_qpsfly_reply_to"


@dataclass(frozen=True)
class Peer:
    """One communication partner: its MAVLink ids and the UDP address it sends from.

    Attributes
    ----------
    sysid, compid : int
        The sender's MAVLink system and component ids.
    address : (host, port) or None
        Its UDP source address; None for a message that did not come through a socket.
    """

    sysid: int
    compid: int
    address: Address | None = None


def stamp_source(msg: Any, address: Address) -> None:
    """Record the UDP address ``msg`` arrived from (the endpoint does this)."""
    setattr(msg, _SOURCE_ATTR, (str(address[0]), int(address[1])))


def source_address(msg: Any) -> Address | None:
    """The UDP address ``msg`` arrived from, or None."""
    return getattr(msg, _SOURCE_ATTR, None)


def peer_of(msg: Any) -> Peer:
    """The :class:`Peer` that sent ``msg``."""
    return Peer(int(msg.get_srcSystem()), int(msg.get_srcComponent()), source_address(msg))


def reply_to(msg: Any, address: Address | None) -> Any:
    """Mark ``msg`` as a reply for ``address`` alone (None: everyone); returns ``msg``."""
    if address is not None:
        setattr(msg, _DEST_ATTR, (str(address[0]), int(address[1])))
    return msg


def destination(msg: Any) -> Address | None:
    """The one address ``msg`` is for, or None for every output and peer."""
    return getattr(msg, _DEST_ATTR, None)
