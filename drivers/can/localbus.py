"""An in-process CAN bus for lockstep simulation: python-can ``BusABC`` without copies through ``deepcopy``.

``LocalBus(channel)``: every ``LocalBus`` of the same channel name in this process receives every frame the
others send (not its own unless ``receive_own_messages=True``), in send order. Like python-can's ``virtual``
interface, but for one thread: frames wait in a plain ``deque`` per participant, and each frame is copied once
by filling a ``can.Message``'s slots (the sender may reuse its message object: the CiA 402 master rewrites its
preallocated RPDOs every cycle). ``virtual`` deep-copies every frame (``copy.deepcopy``, ~30 us) and passes it
through a locked ``queue.Queue``; in a lockstep trial that was ~3 s of every ~10 s. Use ``virtual`` or the
cross-process test bus ``retinject_uds`` when several threads or processes share a bus.

``recv(timeout)`` returns at once when a frame waits; with nothing waiting and ``timeout > 0`` it polls every
0.2 ms until the timeout (only another thread could deliver in the meantime).

Bus errors are injectable as on the test bus: ``bus.state = can.BusState.PASSIVE | ERROR`` on one participant,
``LocalBus.inject_state(channel, state)`` on every participant of a channel. In ``BusState.ERROR`` (bus-off)
``send`` raises ``can.CanOperationError`` and frames sent to it are discarded, as by a controller that left the bus.
"""
from __future__ import annotations

import collections
import time

import can
from can import BusState, Message

from retinject.drivers.can.testbus import rx_message

_CHANNELS: dict[str, list["LocalBus"]] = {}


def _copy(msg: Message, channel: str) -> Message:
    return rx_message(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.is_fd,
                      msg.bitrate_switch, msg.error_state_indicator, msg.dlc,
                      msg.data if msg.data is not None else b"", channel)


class LocalBus(can.BusABC):
    """In-process bus (see the module docstring). ``channel``: name shared by the participants."""

    def __init__(self, channel: str = "local0", can_filters=None, receive_own_messages: bool = False, **kwargs) -> None:
        self.channel = str(channel)
        self.channel_info = f"retinject local bus {self.channel}"
        self._own = bool(receive_own_messages)
        self._q: collections.deque[Message] = collections.deque()
        self._state = BusState.ACTIVE
        _CHANNELS.setdefault(self.channel, []).append(self)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def send(self, msg: Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("local bus: shut down")
        if self._state is BusState.ERROR:
            raise can.CanOperationError("local bus: bus-off")
        if msg.data is not None and len(msg.data) > 64:
            raise ValueError(f"local bus: frame data too long ({len(msg.data)} bytes)")
        for peer in _CHANNELS.get(self.channel, ()):
            if (peer is not self or self._own) and peer._state is not BusState.ERROR:
                peer._q.append(_copy(msg, self.channel))

    def _recv_internal(self, timeout: float | None):
        q = self._q
        if q:
            return q.popleft(), False
        if not timeout:
            return None, False
        t_end = time.monotonic() + timeout
        while not q:
            if time.monotonic() >= t_end:
                return None, False
            time.sleep(0.0002)
        return q.popleft(), False

    def recv(self, timeout: float | None = None) -> Message | None:
        """As ``BusABC.recv``, with a short path for ``timeout=0`` without filters."""
        if timeout == 0 and self._filters is None:
            q = self._q
            return q.popleft() if q else None
        return super().recv(timeout)

    @property
    def state(self) -> BusState:
        return self._state

    @state.setter
    def state(self, new_state: BusState) -> None:
        """Inject a bus state on this participant (ERROR = bus-off: nothing sent or received)."""
        if not isinstance(new_state, BusState):
            raise ValueError(f"local bus: state must be a can.BusState, got {new_state!r}")
        self._state = new_state
        if new_state is BusState.ERROR:
            self._q.clear()

    @classmethod
    def inject_state(cls, channel: str, state: BusState) -> None:
        """Put every participant of ``channel`` (in this process) into ``state``."""
        for peer in list(_CHANNELS.get(str(channel), ())):
            peer.state = state

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        peers = _CHANNELS.get(self.channel)
        if peers is not None:
            if self in peers:
                peers.remove(self)
            if not peers:
                del _CHANNELS[self.channel]
        self._q.clear()
