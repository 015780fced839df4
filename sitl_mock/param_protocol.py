"""The MAVLink parameter protocol of one mock vehicle: PARAM_REQUEST_LIST / _READ, PARAM_SET, PARAM_VALUE.

As ArduPilot answers: a list request streams every parameter with its index (:data:`PARAM_BURST` per
loop turn, so a large table does not hold up the other vehicles); a read by index or by name answers
one PARAM_VALUE (by name with ``param_index`` 65535); a set of a known name stores the value
(:meth:`sitl_mock.params.ParamStore.set` says how) and answers the stored value with index 65535;
an unknown name gets no reply at all. Values go as floats cast from the stored value
(``PARAM_ENCODE_C_CAST``). The storage itself is :mod:`sitl_mock.params`.
"""

from __future__ import annotations

from typing import Any

__all__ = ["PARAM_BURST", "ParamProtocol", "param_name"]

#: Parameters sent per vehicle per loop turn while answering PARAM_REQUEST_LIST.
PARAM_BURST = 20


def param_name(raw: bytes | str) -> str:
    """A parameter id as sent (16 bytes, NUL padded only when shorter) as a str."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


class ParamProtocol:
    """One vehicle's parameter protocol.

    The cursor of a list answer in progress is the endpoint's plain ``param_cursor`` attribute (the
    swarm's loop reads it for every vehicle on every turn).
    """

    def __init__(self, link: Any) -> None:
        self.params = link.params
        self.enc = link.enc
        self.send = link.send
        self.link = link

    def value(self, index: int, reply_index: int) -> None:
        """Queue PARAM_VALUE of parameter ``index``, reported with ``reply_index``."""
        spec, value = self.params.by_index(index)
        self.send(self.enc.param_value_encode(self.params.wire_names[index], value, spec.ptype,
                                              self.params.count, reply_index))

    def read(self, msg: Any) -> None:
        """PARAM_REQUEST_READ: by index when ``param_index >= 0``, else by name."""
        if msg.param_index >= 0:
            if msg.param_index < self.params.count:
                self.value(msg.param_index, msg.param_index)
            return
        name = param_name(msg.param_id)
        if name in self.params:
            self.value(self.params.index_of[name], 65535)

    def set(self, msg: Any) -> None:
        """PARAM_SET: store and answer the stored value; unknown names get no reply."""
        name = param_name(msg.param_id)
        if name not in self.params:
            return  # ArduPilot ignores unknown names: no PARAM_VALUE at all
        self.params.set(name, float(msg.param_value))
        # ArduPilot answers a set with param_index -1 (65535)
        self.value(self.params.index_of[name], 65535)

    def request_list(self) -> None:
        """PARAM_REQUEST_LIST: start (or restart) the list answer."""
        self.link.param_cursor = 0

    def pump(self) -> None:
        """Send the next burst of a PARAM_REQUEST_LIST answer."""
        c = self.link.param_cursor
        if c is None:
            return
        end = min(c + PARAM_BURST, self.params.count)
        for index in range(c, end):
            self.value(index, index)
        self.link.param_cursor = None if end >= self.params.count else end
