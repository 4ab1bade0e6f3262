"""Why a mocap reader dropped a datagram or a frame: one counter per reason, visible to the user."""

from __future__ import annotations

from enum import StrEnum


class DropReason(StrEnum):
    """The reasons a reader throws input away (the ``drops`` counters' keys)."""

    SHORT_DATAGRAM = "short_datagram"  # fewer than 4 bytes: no header
    TRUNCATED = "truncated"  # nDataBytes beyond the datagram, or a field runs past the end
    UNKNOWN_MESSAGE = "unknown_message"  # a message id this reader does not know
    NO_SERVER_INFO = "no_server_info"  # a frame before NAT_SERVERINFO, and no configured version
    UNSUPPORTED_VERSION = "unsupported_version"  # NatNet major < 3 or >= 5, or 0.0.0.0
    BAD_SERVER_INFO = "bad_server_info"  # NAT_SERVERINFO shorter than 279 bytes
    NEGATIVE_COUNT = "negative_count"
    ABSURD_COUNT = "absurd_count"  # count x minimum item size exceeds the bytes left
    BYTE_COUNT_MISMATCH = "byte_count_mismatch"  # a 4.1 section byte count is negative, too big or wrong
    LENGTH_MISMATCH = "length_mismatch"  # consumed bytes differ from nDataBytes
    BAD_STRING = "bad_string"  # a name without a NUL within 256 bytes
    BAD_MODELDEF = "bad_modeldef"
    FOREIGN_SOURCE = "foreign_source"  # a datagram from an address other than the configured server
    DUPLICATE_FRAME = "duplicate_frame"  # the same frame number again
    STALE_FRAME = "stale_frame"  # a frame number older than one already delivered (reordering)
    QUEUE_OVERFLOW = "queue_overflow"  # drain() was not called often enough; the oldest samples went
    SOCKET_ERROR = "socket_error"
    INTERNAL_ERROR = "internal_error"  # a bug: an unexpected exception while handling one datagram


class ParseError(ValueError):
    """A datagram failed to decode; ``reason`` says why (one of :class:`DropReason`)."""

    def __init__(self, reason: DropReason, detail: str = "") -> None:
        super().__init__(f"{reason.value}: {detail}" if detail else reason.value)
        self.reason = reason
        self.detail = detail
