"""The 80-byte wire record of the test bus ``retinject_uds`` (``retinject.drivers.can.testbus``), defined once.

One record per CAN frame (or bus-state injection); a packet on the bus carries 1..``MAX_BATCH`` records. The
same records are what the CiA 402 master's cycle kernel (``retinject.drivers.can.cycle_kernel``) reads and writes, on the
test bus's record port (``retinject.drivers.can.record_port``) or filled from python-can ``Message`` objects.

Layout ``RECORD = struct.Struct("<BBBBId64s")`` (little-endian, no padding):

===========  ======  ====  =========================================================================
offset       bytes   name  meaning
===========  ======  ====  =========================================================================
0            1       kind  ``KIND_FRAME`` (a CAN frame) or ``KIND_STATE`` (a bus-state injection)
1            1       flags ``F_EXT``, ``F_RTR``, ``F_ERR``, ``F_FD``, ``F_BRS``, ``F_ESI``
2            1       dlc   data length (bytes; for a remote frame the requested length)
3            1       state bus state of a ``KIND_STATE`` record: ``STATE_CODE`` (0 active, 1 passive, 2 bus-off)
4            4       id    arbitration id
8            8       t     sender's timestamp (s; informative)
16 (``DATA``) 64     data  the frame's data, zero-padded
===========  ======  ====  =========================================================================
"""
from __future__ import annotations

import struct

from can import BusState

RECORD = struct.Struct("<BBBBId64s")  # kind, flags, dlc, state, arbitration_id, timestamp, data
REC = RECORD.size  # 80 bytes per record
DATA = 16  # offset of the data bytes in a record
MAX_DATA = 64
MAX_BATCH = 32  # records per packet at most (a ``send_many`` of a control cycle)
KIND_FRAME, KIND_STATE = 0, 1
F_EXT, F_RTR, F_ERR, F_FD, F_BRS, F_ESI = 1, 2, 4, 8, 16, 32
STATE_CODE = {BusState.ACTIVE: 0, BusState.PASSIVE: 1, BusState.ERROR: 2}
CODE_STATE = {v: k for k, v in STATE_CODE.items()}
STATE_BUS_OFF = STATE_CODE[BusState.ERROR]

assert REC == 80 and struct.calcsize("<BBBBId") == DATA
