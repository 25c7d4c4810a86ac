"""The UDS DTC status byte (ISO 14229-1, annex D.2): what ``FDI_DTC.DTC_Status`` carries.

One definition for the ECU's Dem, its transmit side and every reader of its frames.
``docs/contract.md`` gives the meaning of each bit as this ECU sets it.
"""

TEST_FAILED = 0x01
TEST_FAILED_THIS_OPERATION_CYCLE = 0x02
PENDING_DTC = 0x04
CONFIRMED_DTC = 0x08
TEST_NOT_COMPLETED_SINCE_LAST_CLEAR = 0x10
TEST_FAILED_SINCE_LAST_CLEAR = 0x20
TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE = 0x40
WARNING_INDICATOR_REQUESTED = 0x80

#: Status byte after ClearDiagnosticInformation and at power-up.
STATUS_AFTER_CLEAR = TEST_NOT_COMPLETED_SINCE_LAST_CLEAR | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE  # 0x50

#: Short names of the bits, bit 0 first (``status_text``).
BIT_NAMES = ("TF", "TFTOC", "PDTC", "CDTC", "TNCSLC", "TFSLC", "TNCTOC", "WIR")


def status_text(status: int) -> str:
    """Short names of the set status bits, e.g. ``"TF TFTOC PDTC CDTC TFSLC"``."""
    return " ".join(n for b, n in enumerate(BIT_NAMES) if status >> b & 1) or "-"
