"""CiA 301 texts of SDO abort codes (the ``ABORT_*`` codes of ``retinject.vocab.cia402``), from the ``canopen``
package's table (``canopen.sdo.exceptions.SdoAbortedError.CODES``): the one table the master, the daemon's
messages and the tests use."""
from __future__ import annotations


def sdo_abort_text(code: int) -> str:
    """CiA 301 text of an SDO abort code (``canopen``'s table), e.g. 0x06020000 -> 'Object does not exist'."""
    from canopen.sdo.exceptions import SdoAbortedError

    return SdoAbortedError.CODES.get(int(code) & 0xFFFFFFFF, "unknown abort code")


def abort_description(code: int) -> str:
    """``SDO abort 0x06020000 (Object does not exist)``."""
    return f"SDO abort 0x{int(code) & 0xFFFFFFFF:08X} ({sdo_abort_text(code)})"
