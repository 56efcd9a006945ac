"""Bus I/O on the asyncio loop (the imperative shell; the codec stays pure).

Any python-can interface by its usual names (`interface="socketcan", channel="vcan0"`,
`"virtual"`, ...).  Unset fields fall back to python-can's own conventions
(environment `CAN_INTERFACE`, `CAN_CHANNEL`, ... and the config files) unless
`ignore_config` is set, which a service under a dynamic user should do.

The link itself (reception on the loop, sending, bus errors, reconnecting) is
`lateral_can.can.link.BusLink`, re-exported here.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import can

from .link import BusLink, LinkEvent, LinkParams, LinkState

__all__ = ["BusLink", "BusParams", "LinkEvent", "LinkParams", "LinkState", "bus_opener", "open_bus"]


@dataclass(frozen=True)
class BusParams:
    interface: str | None = None     # python-can interface name; None: from python-can's config
    channel: str | None = None       # e.g. "vcan0", "can0"; None: from python-can's config
    bitrate: int | None = None       # ignored by socketcan (set with ip link / systemd-networkd)
    fd: bool = False
    receive_own_messages: bool = False
    ignore_config: bool = False      # do not read python-can's environment and config files


def open_bus(params: BusParams, can_filters: list[dict] | None = None) -> can.BusABC:
    """Open the bus; a bad interface or channel raises can.CanError / ValueError / OSError (socketcan: ENODEV)."""
    kwargs: dict = {"fd": params.fd, "receive_own_messages": params.receive_own_messages}
    if params.interface is not None:
        kwargs["interface"] = params.interface
    if params.channel is not None:
        kwargs["channel"] = params.channel
    if params.bitrate is not None:
        kwargs["bitrate"] = params.bitrate
    if can_filters:
        kwargs["can_filters"] = can_filters
    if params.ignore_config:
        kwargs["ignore_config"] = True
    return can.Bus(**kwargs)


def bus_opener(params: BusParams, can_filters: list[dict] | None = None) -> Callable[[], can.BusABC]:
    """``open_bus`` with these arguments, for ``BusLink(opener=...)`` to reconnect with."""
    return functools.partial(open_bus, params, can_filters)
