"""Minimal EBML (the binary format under Matroska) encoding, and a header reader.

Just what :mod:`capture.mkv_writer` needs to write Azure Kinect recordings, and what
:mod:`capture.mkv_reader` needs to tell a truncated file from a foreign one. An EBML
element is ``ID | size | payload``: the ID keeps its own length marker (1–4 bytes, written
as given), the size is a variable-length integer ("vint": the count of leading zero bits
says how many bytes follow), and a master element's payload is a run of child elements.
A size whose value bits are all ones means "unknown": a streaming writer uses it for the
Segment so that a file cut at any point is still readable.

Reference: RFC 8794 (EBML) and RFC 9559 (Matroska).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import BinaryIO

# Matroska element IDs used by PINA Studio (RFC 9559), grouped by parent.
EBML = 0x1A45DFA3
EBML_VERSION, EBML_READ_VERSION, EBML_MAX_ID_LENGTH, EBML_MAX_SIZE_LENGTH = 0x4286, 0x42F7, 0x42F2, 0x42F3
DOC_TYPE, DOC_TYPE_VERSION, DOC_TYPE_READ_VERSION = 0x4282, 0x4287, 0x4285
VOID = 0xEC
SEGMENT = 0x18538067
SEEK_HEAD, SEEK, SEEK_ID, SEEK_POSITION = 0x114D9B74, 0x4DBB, 0x53AB, 0x53AC
INFO, TIMESTAMP_SCALE, DURATION, TITLE, MUXING_APP, WRITING_APP = 0x1549A966, 0x2AD7B1, 0x4489, 0x7BA9, 0x4D80, 0x5741
TRACKS, TRACK_ENTRY, TRACK_NUMBER, TRACK_UID, TRACK_TYPE, FLAG_LACING = 0x1654AE6B, 0xAE, 0xD7, 0x73C5, 0x83, 0x9C
NAME, CODEC_ID, CODEC_PRIVATE, DEFAULT_DURATION = 0x536E, 0x86, 0x63A2, 0x23E383
VIDEO, PIXEL_WIDTH, PIXEL_HEIGHT = 0xE0, 0xB0, 0xBA
ATTACHMENTS, ATTACHED_FILE, FILE_NAME, FILE_MIME_TYPE, FILE_DATA, FILE_UID = (
    0x1941A469, 0x61A7, 0x466E, 0x4660, 0x465C, 0x46AE)
TAGS, TAG, TARGETS, TARGET_TYPE, TAG_TRACK_UID, TAG_ATTACHMENT_UID = 0x1254C367, 0x7373, 0x63C0, 0x63CA, 0x63C5, 0x63C6
SIMPLE_TAG, TAG_NAME, TAG_STRING = 0x67C8, 0x45A3, 0x4487
CLUSTER, CLUSTER_TIMESTAMP, SIMPLE_BLOCK = 0x1F43B675, 0xE7, 0xA3
CUES, CUE_POINT, CUE_TIME, CUE_TRACK_POSITIONS, CUE_TRACK, CUE_CLUSTER_POSITION = (
    0x1C53BB6B, 0xBB, 0xB3, 0xB7, 0xF7, 0xF1)

TRACK_TYPE_VIDEO = 1

UNKNOWN_SIZE_8 = b"\x01\xff\xff\xff\xff\xff\xff\xff"
"""An 8-byte "unknown" size: the Segment's size until a clean close patches it."""


def encode_id(element_id: int) -> bytes:
    """An element ID as stored (its length marker is part of the number)."""
    return element_id.to_bytes((element_id.bit_length() + 7) // 8, "big")


def encode_size(size: int, length: int | None = None) -> bytes:
    """``size`` as a vint of ``length`` bytes (the shortest that fits when None)."""
    if length is None:
        length = 1
        while size >= (1 << (7 * length)) - 1:  # all-ones is reserved for "unknown"
            length += 1
    if not 1 <= length <= 8 or size >= (1 << (7 * length)) - 1:
        raise ValueError(f"size {size} does not fit a {length}-byte EBML vint")
    return (size | (1 << (7 * length))).to_bytes(length, "big")


def element(element_id: int, payload: bytes) -> bytes:
    """A complete element: ID, size, payload."""
    return encode_id(element_id) + encode_size(len(payload)) + payload


def master(element_id: int, *children: bytes) -> bytes:
    """A master element whose payload is the concatenation of ``children``."""
    return element(element_id, b"".join(children))


def uint(element_id: int, value: int) -> bytes:
    """An unsigned-integer element in the fewest bytes (at least one)."""
    if value < 0:
        raise ValueError(f"EBML unsigned integer cannot be negative: {value}")
    return element(element_id, value.to_bytes(max(1, (value.bit_length() + 7) // 8), "big"))


def string(element_id: int, value: str) -> bytes:
    """A UTF-8 (or ASCII) string element."""
    return element(element_id, value.encode("utf-8"))


def float64(element_id: int, value: float) -> bytes:
    """An 8-byte IEEE float element."""
    return element(element_id, struct.pack(">d", value))


def void(total_length: int) -> bytes:
    """A Void element that occupies exactly ``total_length`` bytes (≥ 2), for space
    reserved now and overwritten on close."""
    if total_length < 2:
        raise ValueError("a Void element needs at least 2 bytes")
    for size_length in range(1, 9):
        payload = total_length - 1 - size_length
        if 0 <= payload < (1 << (7 * size_length)) - 1:
            return encode_id(VOID) + encode_size(payload, size_length) + bytes(payload)
    raise ValueError(f"cannot build a Void of {total_length} bytes")


@dataclass(frozen=True)
class ElementHeader:
    """Where an element sits in a file: ``offset`` of its ID, ``data_offset`` of its
    payload, and ``size`` (None when the file says "unknown")."""

    element_id: int
    offset: int
    data_offset: int
    size: int | None

    @property
    def end(self) -> int | None:
        return None if self.size is None else self.data_offset + self.size


def _read_vint(stream: BinaryIO, keep_marker: bool) -> tuple[int, int] | None:
    """Read one vint; returns (value, length in bytes) or None at end of file/garbage."""
    first = stream.read(1)
    if not first or first[0] == 0:
        return None
    length = 9 - first[0].bit_length()
    rest = stream.read(length - 1)
    if len(rest) != length - 1:
        return None
    value = int.from_bytes(first + rest, "big")
    if not keep_marker:
        value &= (1 << (7 * length)) - 1
    return value, length


def read_element_header(stream: BinaryIO) -> ElementHeader | None:
    """The header of the element at the stream's position, or None if the bytes there
    are missing (end of file) or not an EBML header. Leaves the stream at its payload."""
    offset = stream.tell()
    element_id = _read_vint(stream, keep_marker=True)
    if element_id is None or element_id[1] > 4:
        return None
    size = _read_vint(stream, keep_marker=False)
    if size is None:
        return None
    value, length = size
    unknown = value == (1 << (7 * length)) - 1
    return ElementHeader(element_id[0], offset, stream.tell(), None if unknown else value)
