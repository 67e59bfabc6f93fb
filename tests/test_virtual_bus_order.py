"""The in-process bus (`--interface virtual`) gives every node the frames in one order, as a CAN
bus does: a node's answer to a frame never reaches a third node before the frame itself.

python-can's VirtualBus copies a frame into its receivers' queues one after the other; a sender
slow between two copies (here: a frame whose copy takes 30 ms; in a run: a thread preempted
under load) let the answer overtake it, and the logger saw a cycle's TPDO after the next SYNC.
"""

from __future__ import annotations

import threading
import time

import can

from can_bridge.bus import OrderedVirtualBus, make_bus


class SlowCopy(can.Message):
    """A frame whose copy into each receive queue takes a while."""

    def __deepcopy__(self, memo):
        time.sleep(0.03)
        return can.Message(
            timestamp=self.timestamp,
            arbitration_id=self.arbitration_id,
            data=bytes(self.data),
            is_extended_id=False,
        )


def _answer_each(bus, n: int) -> threading.Thread:
    """Answer each of ``n`` frames 0x080 with a frame 0x181 carrying the same byte."""

    def run() -> None:
        for _ in range(n):
            m = bus.recv(5.0)
            assert m is not None
            bus.send(can.Message(arbitration_id=0x181, data=bytes(m.data), is_extended_id=False))

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_an_answer_never_overtakes_the_frame_it_answers():
    channel = f"order-{id(object())}"
    # queue order on the channel: sender, answerer, listener (the sender copies to the
    # answerer first, the listener second)
    sender, answerer, listener = (make_bus("virtual", channel) for _ in range(3))
    try:
        assert isinstance(sender, OrderedVirtualBus)
        n = 5
        t = _answer_each(answerer, n)
        for k in range(n):
            sender.send(SlowCopy(arbitration_id=0x080, data=bytes([k]), is_extended_id=False))
        t.join(10)
        got = list(iter(lambda: listener.recv(0.5), None))
        seen = [(m.arbitration_id, m.data[0]) for m in got]
        assert len(seen) == 2 * n
        for k in range(n):
            assert seen.index((0x080, k)) < seen.index((0x181, k)), seen
        # the frames' times (taken as each is sent) rise in the order they arrive
        times = [m.timestamp for m in got]
        assert times == sorted(times)
    finally:
        for b in (sender, answerer, listener):
            b.shutdown()


def test_the_channel_lock_goes_with_the_channel():
    channel = f"lock-{id(object())}"
    a, b = make_bus("virtual", channel), make_bus("virtual", channel)
    assert a._send_lock is b._send_lock and channel in OrderedVirtualBus._locks
    a.shutdown()
    assert channel in OrderedVirtualBus._locks
    b.shutdown()
    assert channel not in OrderedVirtualBus._locks
    c, d = make_bus("virtual", channel), make_bus("virtual", channel)  # the channel anew
    c.send(can.Message(arbitration_id=1, is_extended_id=False))
    assert d.recv(1.0).arbitration_id == 1
    c.shutdown()
    d.shutdown()
