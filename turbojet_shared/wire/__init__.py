"""The CAN wire contract: DBC access, E2E protection, packing/parsing, offline quantisation.

* :mod:`turbojet_shared.wire.e2e` -- CRC-8 SAE J1850 and the 0..14 alive counter (pure functions).
* :mod:`turbojet_shared.wire.codec` -- :class:`Packer` / :class:`Parser` over ``dbc/turbojet.dbc``.
* :mod:`turbojet_shared.wire.secoc` / :mod:`turbojet_shared.wire.fvm` -- the SecOC-style trailer
  and the freshness manager (trips, monotonic ticks, challenge-response synchronisation).
* :mod:`turbojet_shared.wire.quantize` -- the numbers the wire carries, without building frames
  (its scalar ``quantize`` function is not re-exported here: the name is the submodule's).
"""

from turbojet_shared.wire.codec import (
    EncodeValueError,
    Frame,
    MessageState,
    Packer,
    Parser,
    Rejection,
    dbc_path,
    decode_log,
    load_database,
)
from turbojet_shared.wire.e2e import CounterCheck, CounterStatus, compute_crc, crc8_j1850
from turbojet_shared.wire.quantize import Quantizer, quantize_array

__all__ = [
    "CounterCheck",
    "CounterStatus",
    "EncodeValueError",
    "Frame",
    "MessageState",
    "Packer",
    "Parser",
    "Quantizer",
    "Rejection",
    "compute_crc",
    "crc8_j1850",
    "dbc_path",
    "decode_log",
    "load_database",
    "quantize_array",
]
