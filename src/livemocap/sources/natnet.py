"""OptiTrack NatNet (Motive) receiver: NatNet 3.x and 4.x bitstreams over UDP.

Wire format (read from NaturalPoint's published PacketClient and NatNetClient samples, SDK 3.1 to
4.x; docs/ingest.md lists every field). Every packet is a little-endian header ``uint16 message
id, uint16 payload bytes`` followed by the payload:

* ``NAT_CONNECT`` (0) client -> server; ``NAT_SERVERINFO`` (1) answers with the sender block
  (``char name[256], uint8 version[4], uint8 natnet_version[4]``) and, from NatNet 3, the
  server's clock frequency, data port, multicast flag and group.
* ``NAT_REQUEST_MODELDEF`` (4) -> ``NAT_MODELDEF`` (5): data descriptions (marker sets, rigid
  bodies, skeletons made of rigid-body bones with parent ids and offsets, force plates, devices,
  cameras, assets). From 4.1 every description carries its size in bytes; from 4.2 a rigid body
  description carries a rest orientation.
* ``NAT_FRAMEOFDATA`` (7): frame number, marker sets, legacy unlabelled markers, rigid bodies,
  skeletons (their bones as rigid bodies whose id is ``skeleton id << 16 | bone id``), assets
  (4.1+), labelled markers, force plates, devices, then timecode, timestamps and flags (bit 1:
  "tracked models changed", which makes this receiver ask for the descriptions again). From 4.1
  every block count is followed by the block's size in bytes.
* ``NAT_REQUEST`` (2) / ``NAT_RESPONSE`` (3) carry text commands ("Bitstream,3.1").
  ``NAT_KEEPALIVE`` (10) keeps a unicast subscription alive.

Data reaches the receiver on the data port (multicast, default 239.255.42.99:1511) or, in
unicast, on the command socket that sent ``NAT_CONNECT``. Skeleton bones arrive in local
(parent-relative) or global space depending on Motive's streaming setting; both are published as
local rotations and translations, metres, Y up (``up_axis="z"`` converts a Z-up stream).
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from livemocap.errors import SourceError
from livemocap.model import Skeleton
from livemocap.sources.receiver import (
    AxesMap,
    BusSink,
    DatagramError,
    Receiver,
    WorldToLocal,
    open_udp,
    subject_name,
)
from livemocap.transforms.axes import basis_rotation, change_basis

__all__ = [
    "DEFAULT_COMMAND_PORT",
    "DEFAULT_DATA_PORT",
    "DEFAULT_MULTICAST_GROUP",
    "SUPPORTED_VERSIONS",
    "FrameOfData",
    "LabeledMarkers",
    "MarkerSetDescription",
    "ModelDefinitions",
    "NatNetReceiver",
    "RigidBodies",
    "RigidBodyDescription",
    "ServerInfo",
    "SkeletonData",
    "SkeletonDescription",
    "decode_frame",
    "decode_model_definitions",
    "decode_server_info",
    "split_packet",
]

log = logging.getLogger(__name__)

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
DEFAULT_MULTICAST_GROUP = "239.255.42.99"
#: Bitstream versions (major, minor) this receiver decodes.
SUPPORTED_VERSIONS = ((3, 0), (3, 1), (4, 0), (4, 1), (4, 2))
#: Cap on any count field: far above real scenes, low enough that garbage cannot allocate much.
MAX_COUNT = 10_000
_MAX_NAME = 256

NatNetVersion = tuple[int, int]
I32 = struct.Struct("<i")
_unpack_i32 = I32.unpack_from
_I2 = struct.Struct("<ii")
# After the labelled markers and force plates/devices: timecode, subframe, timestamp, the three
# camera timestamps (3.0+), the precision timestamp (4.1+), params.
_TAIL_30 = struct.Struct("<IIdQQQh")
_TAIL_41 = struct.Struct("<IIdQQQIIh")
_HEADER = struct.Struct("<HH")
_F3 = struct.Struct("<3f")
_F4 = struct.Struct("<4f")

# Rigid body record of a frame, NatNet 3.0 and later: id, position, orientation (x, y, z, w),
# mean marker error, params (bit 0: tracking valid). 38 bytes, packed.
_RB_DTYPE = np.dtype(
    [("id", "<i4"), ("pos", "<f4", 3), ("rot", "<f4", 4), ("err", "<f4"), ("params", "<i2")]
)
# Labelled marker record, NatNet 3.0 and later: id (model << 16 | marker), position, size,
# params (bit 0 occluded, 1 point-cloud solved, 2 model solved), residual (metres).
_LM_DTYPE = np.dtype(
    [("id", "<i4"), ("pos", "<f4", 3), ("size", "<f4"), ("params", "<i2"), ("res", "<f4")]
)


# ------------------------------------------------------------------------------------------
# Decoded objects


@dataclass(slots=True)
class ServerInfo:
    """The server's answer to ``NAT_CONNECT``.

    Attributes:
        application: sending application name ("Motive").
        version: application version (4 numbers).
        natnet_version: NatNet bitstream version the server speaks (4 numbers).
        clock_frequency: ticks per second of the server's high-resolution clock (0 if absent).
        data_port: UDP data port (0 if absent).
        multicast: True if frames are multicast.
        multicast_group: dotted group address ("" if absent).
    """

    application: str
    version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_frequency: int = 0
    data_port: int = 0
    multicast: bool = False
    multicast_group: str = ""


@dataclass(slots=True)
class RigidBodyDescription:
    """A rigid body, or a skeleton bone.

    Attributes:
        name: its name.
        id: streaming id (a bone id for skeleton bones).
        parent_id: parent's id, -1 if none.
        offset: (3,) position offset from the parent, metres.
        rotation: (4,) w, x, y, z rest orientation relative to the parent (NatNet 4.2+; identity
            before).
        marker_offsets: (M, 3) marker positions relative to the body, metres.
        marker_labels: (M,) required active labels (0 when unspecified).
        marker_names: (M,) marker names (NatNet 4.0+; empty strings before).
    """

    name: str
    id: int
    parent_id: int
    offset: NDArray[np.float64]
    rotation: NDArray[np.float64]
    marker_offsets: NDArray[np.float64]
    marker_labels: NDArray[np.int32]
    marker_names: tuple[str, ...]


@dataclass(slots=True)
class SkeletonDescription:
    """A skeleton: a name, an id and its bones in description order."""

    name: str
    id: int
    bones: list[RigidBodyDescription]


@dataclass(slots=True)
class MarkerSetDescription:
    """A marker set: a name and its marker labels in frame order."""

    name: str
    labels: tuple[str, ...]


@dataclass(slots=True)
class ModelDefinitions:
    """Everything a ``NAT_MODELDEF`` describes.

    Attributes:
        marker_sets, rigid_bodies, skeletons: the descriptions this receiver uses.
        skipped: how many descriptions of other kinds were read past, by type number (3 force
            plate, 4 device, 5 camera, 6 asset).
    """

    marker_sets: list[MarkerSetDescription] = field(default_factory=list)
    rigid_bodies: list[RigidBodyDescription] = field(default_factory=list)
    skeletons: list[SkeletonDescription] = field(default_factory=list)
    skipped: dict[int, int] = field(default_factory=dict)


@dataclass(slots=True)
class RigidBodies:
    """Rigid bodies (or a skeleton's bones) of one frame: views of the packet's records.

    Attributes:
        records: (N,) records as streamed (id, position, orientation x y z w, error, params).
        bones: True for a skeleton's bones (ids are ``skeleton id << 16 | bone id``).
    """

    records: NDArray[np.void]
    bones: bool = False

    @property
    def raw_ids(self) -> NDArray[np.int32]:
        """(N,) int32 ids as streamed (for bones: ``skeleton id << 16 | bone id``)."""
        out: NDArray[np.int32] = self.records["id"]
        return out

    @property
    def positions(self) -> NDArray[np.float32]:
        """(N, 3) float32 positions, metres."""
        out: NDArray[np.float32] = self.records["pos"]
        return out

    @property
    def rotations(self) -> NDArray[np.float32]:
        """(N, 4) float32 orientations as sent: x, y, z, w."""
        out: NDArray[np.float32] = self.records["rot"]
        return out

    @property
    def errors(self) -> NDArray[np.float32]:
        """(N,) float32 mean marker error, metres."""
        out: NDArray[np.float32] = self.records["err"]
        return out

    @property
    def params(self) -> NDArray[np.int16]:
        """(N,) int16 flags; bit 0: tracked in this frame (see :attr:`valid`)."""
        out: NDArray[np.int16] = self.records["params"]
        return out

    @property
    def ids(self) -> NDArray[np.int32]:
        """(N,) int32 ids (for bones: the bone id, the low 16 bits of the streamed id)."""
        if self.bones:
            out: NDArray[np.int32] = self.raw_ids & 0xFFFF
            return out
        return self.raw_ids

    @property
    def valid(self) -> NDArray[np.bool_]:
        """(N,) bool, tracked in this frame."""
        out: NDArray[np.bool_] = (self.params & 1) != 0
        return out


@dataclass(slots=True)
class SkeletonData:
    """One skeleton in a frame: its id and its bones."""

    id: int
    bones: RigidBodies


@dataclass(slots=True)
class LabeledMarkers:
    """Labelled markers of one frame (views of the packet; the properties decode on use).

    Attributes:
        records: (N,) records as streamed: id (model << 16 | marker), position, size, params,
            residual.
    """

    records: NDArray[np.void]

    @property
    def model_ids(self) -> NDArray[np.int32]:
        """(N,) int32 id of the model (asset) each marker belongs to (0: none)."""
        out: NDArray[np.int32] = self.records["id"] >> 16
        return out

    @property
    def marker_ids(self) -> NDArray[np.int32]:
        """(N,) int32 marker id within its model."""
        out: NDArray[np.int32] = self.records["id"] & 0xFFFF
        return out

    @property
    def positions(self) -> NDArray[np.float32]:
        """(N, 3) float32 metres."""
        out: NDArray[np.float32] = self.records["pos"]
        return out

    @property
    def sizes(self) -> NDArray[np.float32]:
        """(N,) float32 marker diameters, metres."""
        out: NDArray[np.float32] = self.records["size"]
        return out

    @property
    def occluded(self) -> NDArray[np.bool_]:
        """(N,) bool."""
        out: NDArray[np.bool_] = (self.records["params"] & 1) != 0
        return out

    @property
    def residuals(self) -> NDArray[np.float32]:
        """(N,) float32 metres."""
        out: NDArray[np.float32] = self.records["res"]
        return out


@dataclass(slots=True)
class FrameOfData:
    """A decoded ``NAT_FRAMEOFDATA``.

    Attributes:
        frame_number: Motive's frame counter.
        marker_sets: (name, (N, 3) float32 positions in metres) per marker set.
        unlabeled: (N, 3) float32 legacy "other" marker positions.
        rigid_bodies: the rigid bodies.
        skeleton_list: the skeletons, or None when they are all in :attr:`skeleton_block`
            (see :attr:`skeletons` for either).
        labeled: the labelled markers.
        timecode, timecode_sub: SMPTE timecode (packed hh:mm:ss:ff) and subframe.
        timestamp: seconds since the start of capture.
        stamp_mid_exposure, stamp_received, stamp_transmit: server clock ticks (0 if absent).
        precision_secs, precision_frac: precision (PTP) timestamp, NatNet 4.1+ (0 if absent).
        params: frame flags; bit 0 recording, bit 1 tracked models changed.
        assets: number of assets (NatNet 4.1+).
        force_plates, devices: numbers of force plates and devices (data not decoded).
        skeleton_block: (S, B) bone records of all S skeletons when every skeleton has the same
            number of bones B (the common case: one view of the packet, no per-skeleton
            objects), else None.
        skeleton_ids: (S,) the skeleton ids of :attr:`skeleton_block`.
        skeleton_floats: (S, B, 7) float32 view of the same bones' ``x y z qx qy qz qw``.
    """

    frame_number: int
    marker_sets: list[tuple[str, NDArray[np.float32]]]
    unlabeled: NDArray[np.float32]
    rigid_bodies: RigidBodies
    skeleton_list: list[SkeletonData] | None
    labeled: LabeledMarkers
    timecode: int = 0
    timecode_sub: int = 0
    timestamp: float = 0.0
    stamp_mid_exposure: int = 0
    stamp_received: int = 0
    stamp_transmit: int = 0
    precision_secs: int = 0
    precision_frac: int = 0
    params: int = 0
    assets: int = 0
    force_plates: int = 0
    devices: int = 0
    skeleton_block: NDArray[np.void] | None = None
    skeleton_ids: tuple[int, ...] = ()
    skeleton_floats: NDArray[np.float32] | None = None

    @property
    def skeletons(self) -> list[SkeletonData]:
        """The skeletons in stream order."""
        if self.skeleton_list is None:
            block = self.skeleton_block
            assert block is not None
            self.skeleton_list = [
                SkeletonData(sk_id, RigidBodies(block[k], True))
                for k, sk_id in enumerate(self.skeleton_ids)
            ]
        return self.skeleton_list

    @property
    def recording(self) -> bool:
        """Motive was recording this frame."""
        return bool(self.params & 0x01)

    @property
    def models_changed(self) -> bool:
        """The tracked model list changed: the data descriptions must be requested again."""
        return bool(self.params & 0x02)


# ------------------------------------------------------------------------------------------
# Decoding


class _Reader:
    """Bounds-checked little-endian reads over one payload; errors carry the byte offset."""

    __slots__ = ("data", "end", "pos")

    def __init__(self, data: bytes, start: int = 0) -> None:
        self.data = data
        self.pos = start
        self.end = len(data)

    def need(self, n: int, what: str) -> int:
        p = self.pos
        if n < 0 or p + n > self.end:
            raise DatagramError(
                "truncated", f"{what} needs {n} bytes, {self.end - p} left", offset=p
            )
        self.pos = p + n
        return p

    def i32(self, what: str) -> int:
        p = self.pos
        if p + 4 > self.end:
            raise DatagramError("truncated", f"{what} needs 4 bytes, {self.end - p} left", p)
        self.pos = p + 4
        v: int = _unpack_i32(self.data, p)[0]
        return v

    def count(self, what: str) -> int:
        p = self.pos
        if p + 4 > self.end:
            raise DatagramError("truncated", f"{what} needs 4 bytes, {self.end - p} left", p)
        self.pos = p + 4
        n: int = _unpack_i32(self.data, p)[0]
        if not 0 <= n <= MAX_COUNT:
            raise DatagramError("malformed", f"{what} is {n}, expected 0-{MAX_COUNT}", offset=p)
        return n

    def unpack(self, st: struct.Struct, what: str) -> tuple[object, ...]:
        p = self.need(st.size, what)
        return st.unpack_from(self.data, p)

    def floats(self, n: int, what: str) -> NDArray[np.float32]:
        p = self.need(4 * n, what)
        return np.frombuffer(self.data, "<f4", n, p)

    def records(self, dtype: np.dtype[np.void], n: int, what: str) -> NDArray[np.void]:
        p = self.need(dtype.itemsize * n, what)
        return np.frombuffer(self.data, dtype, n, p)

    def string(self, what: str) -> str:
        p = self.pos
        end = self.data.find(b"\0", p, min(self.end, p + _MAX_NAME))
        if end < 0:
            reason = "truncated" if self.end - p < _MAX_NAME else "malformed"
            raise DatagramError(reason, f"{what}: no NUL within {_MAX_NAME} bytes", offset=p)
        self.pos = end + 1
        try:
            return self.data[p:end].decode("utf-8")
        except UnicodeDecodeError:
            raise DatagramError("malformed", f"{what} is not UTF-8", offset=p) from None

    def block(self, sized: bool, what: str) -> tuple[int, int]:
        """A frame block's ``count`` (and, 4.1+, ``size``): (count, end position or -1)."""
        p = self.pos
        if not sized:
            return self.count(f"{what} count"), -1
        if p + 8 > self.end:
            self.count(f"{what} count")  # the error names the field that ran out
            self.i32(f"{what} size")
        n, size = _I2.unpack_from(self.data, p)
        if not 0 <= n <= MAX_COUNT:
            raise DatagramError(
                "malformed", f"{what} count is {n}, expected 0-{MAX_COUNT}", offset=p
            )
        self.pos = p + 8
        if size < 0 or p + 8 + size > self.end:
            raise DatagramError("truncated", f"{what} size claims {size} bytes", offset=p + 4)
        return n, p + 8 + size

    def sized_block(self, version: NatNetVersion, what: str) -> int:
        """Read a 4.1+ block size field; returns the position the block must end at (-1 if none)."""
        if version < (4, 1):
            return -1
        p = self.pos
        n = self.i32(f"{what} size")
        if n < 0 or self.pos + n > self.end:
            raise DatagramError("truncated", f"{what} claims {n} bytes", offset=p)
        return self.pos + n

    def check_block(self, end: int, what: str) -> None:
        if end >= 0 and self.pos != end:
            raise DatagramError(
                "malformed",
                f"{what} size field says it ends at byte {end}, its content ends at {self.pos}",
                offset=self.pos,
            )


def split_packet(data: bytes) -> tuple[int, bytes]:
    """``(message id, payload)`` of a NatNet packet, checking the header's payload length.

    Raises:
        DatagramError: ``truncated`` if shorter than the header says, ``oversized`` if longer.
    """
    if len(data) < 4:
        raise DatagramError("truncated", f"{len(data)} bytes: a NatNet header is 4", offset=0)
    msg, n = _HEADER.unpack_from(data, 0)
    have = len(data) - 4
    if have < n:
        raise DatagramError("truncated", f"payload is {have} bytes, header says {n}", offset=4)
    if have > n:
        raise DatagramError("oversized", f"payload is {have} bytes, header says {n}", offset=4 + n)
    return int(msg), data[4:]


def _check_version(version: NatNetVersion) -> None:
    if tuple(version[:2]) not in SUPPORTED_VERSIONS:
        raise DatagramError(
            "version",
            f"NatNet {version[0]}.{version[1]} is not supported "
            f"(supported: {', '.join(f'{a}.{b}' for a, b in SUPPORTED_VERSIONS)})",
        )


def decode_server_info(payload: bytes) -> ServerInfo:
    """Decode a ``NAT_SERVERINFO`` payload (sender block, then the 3.0+ connection info)."""
    if len(payload) < 264:
        raise DatagramError("truncated", f"server info is {len(payload)} bytes, needs 264")
    name = payload[:256].split(b"\0", 1)[0].decode("utf-8", "replace")
    version = tuple(payload[256:260])
    natnet = tuple(payload[260:264])
    info = ServerInfo(name, version, natnet)  # type: ignore[arg-type]
    if len(payload) >= 279:
        freq, port, multicast = struct.unpack_from("<QH?", payload, 264)
        info.clock_frequency = int(freq)
        info.data_port = int(port)
        info.multicast = bool(multicast)
        info.multicast_group = socket.inet_ntoa(payload[275:279])
    return info


def _rigid_body_description(r: _Reader, version: NatNetVersion) -> RigidBodyDescription:
    name = r.string("rigid body name")
    rb_id = r.i32("rigid body id")
    parent = r.i32("rigid body parent id")
    offset = np.array(r.unpack(_F3, "rigid body offset"), dtype=np.float64)
    rotation = np.array([1.0, 0.0, 0.0, 0.0])
    if version >= (4, 2):
        x, y, z, w = r.unpack(_F4, "rigid body orientation")
        rotation = np.array([w, x, y, z], dtype=np.float64)
    n = r.count("rigid body marker count")
    offsets = r.floats(3 * n, "marker offsets").reshape(n, 3).astype(np.float64)
    labels = np.frombuffer(r.data, "<i4", n, r.need(4 * n, "marker labels")).copy()
    names: tuple[str, ...] = ("",) * n
    if version >= (4, 0):
        names = tuple(r.string("marker name") for _ in range(n))
    return RigidBodyDescription(name, rb_id, parent, offset, rotation, offsets, labels, names)


def _skip_force_plate(r: _Reader) -> None:
    r.i32("force plate id")
    r.string("force plate serial")
    r.need(4 * (2 + 3 + 144 + 12), "force plate geometry")
    r.need(8, "force plate types")
    for _ in range(r.count("force plate channels")):
        r.string("force plate channel name")


def _skip_device(r: _Reader) -> None:
    r.i32("device id")
    r.string("device name")
    r.string("device serial")
    r.need(8, "device types")
    for _ in range(r.count("device channels")):
        r.string("device channel name")


def _skip_camera(r: _Reader) -> None:
    r.string("camera name")
    r.need(28, "camera pose")


def decode_model_definitions(payload: bytes, version: NatNetVersion) -> ModelDefinitions:
    """Decode a ``NAT_MODELDEF`` payload of bitstream ``version`` (major, minor).

    Raises:
        DatagramError: the payload does not follow the version's layout.
    """
    _check_version(version)
    r = _Reader(payload)
    defs = ModelDefinitions()
    for _ in range(r.count("description count")):
        kind = r.i32("description type")
        end = r.sized_block(version, "description")
        if kind == 0:
            name = r.string("marker set name")
            labels = tuple(r.string("marker name") for _ in range(r.count("marker count")))
            defs.marker_sets.append(MarkerSetDescription(name, labels))
        elif kind == 1:
            defs.rigid_bodies.append(_rigid_body_description(r, version))
        elif kind == 2:
            name = r.string("skeleton name")
            sk_id = r.i32("skeleton id")
            bones = [_rigid_body_description(r, version) for _ in range(r.count("bone count"))]
            defs.skeletons.append(SkeletonDescription(name, sk_id, bones))
        elif end >= 0:
            r.pos = end  # 4.1+: unknown and unused kinds are skipped by their size
            defs.skipped[kind] = defs.skipped.get(kind, 0) + 1
        elif kind == 3:
            _skip_force_plate(r)
            defs.skipped[3] = defs.skipped.get(3, 0) + 1
        elif kind == 4:
            _skip_device(r)
            defs.skipped[4] = defs.skipped.get(4, 0) + 1
        elif kind == 5:
            _skip_camera(r)
            defs.skipped[5] = defs.skipped.get(5, 0) + 1
        else:
            raise DatagramError("malformed", f"unknown description type {kind}", offset=r.pos)
        r.check_block(end, "description")
    if r.pos != r.end:
        raise DatagramError(
            "oversized", f"{r.end - r.pos} bytes after the last description", offset=r.pos
        )
    return defs


def _rigid_bodies(r: _Reader, n: int, what: str) -> RigidBodies:
    return RigidBodies(r.records(_RB_DTYPE, n, what) if n else _NO_RECORDS)


_EMPTY_F3 = np.zeros((0, 3), np.float32)


def _uniform_skeletons(
    r: _Reader, n: int, end: int
) -> tuple[NDArray[np.void], NDArray[np.float32], tuple[int, ...]]:
    """The skeleton block as one (S, B) view when all S skeletons have B bones, its floats as
    an (S, B, 7) view, and the skeleton ids; empty ids when the layout is not that.

    Each skeleton is ``int32 id, int32 B`` and B 38-byte records, so equal counts make the
    block a regular array. Returns an empty tuple of ids when the layout is not that (the
    general walk then reads it, with its errors).
    """
    data = r.data
    p = r.pos
    limit = r.end if end < 0 else end
    if p + 8 > limit:
        return _NO_BLOCK, _NO_FLOATS, ()
    first, bones = _I2.unpack_from(data, p)
    stride = 8 + 38 * bones
    if not 0 < bones <= MAX_COUNT or p + n * stride > limit:
        return _NO_BLOCK, _NO_FLOATS, ()
    ids = [first]
    for k in range(1, n):
        sk_id, count = _I2.unpack_from(data, p + k * stride)
        if count != bones:
            return _NO_BLOCK, _NO_FLOATS, ()
        ids.append(sk_id)
    block = np.ndarray((n, bones), _RB_DTYPE, data, p + 8, (stride, 38))
    floats = np.ndarray((n, bones, 7), _LE_F4, data, p + 12, (stride, 38, 4))
    r.pos = p + n * stride
    return block, floats, tuple(ids)


_LE_F4 = np.dtype("<f4")
_NO_BLOCK = np.zeros((0, 0), _RB_DTYPE)
_NO_FLOATS = np.zeros((0, 0, 7), _LE_F4)
_NO_RECORDS = np.zeros(0, _RB_DTYPE)
_NO_MARKERS = np.zeros(0, _LM_DTYPE)
for _empty in (_NO_BLOCK, _NO_FLOATS, _NO_RECORDS, _NO_MARKERS):
    _empty.flags.writeable = False  # shared by every frame, like the packet views


def decode_frame(payload: bytes, version: NatNetVersion) -> FrameOfData:
    """Decode a ``NAT_FRAMEOFDATA`` payload of bitstream ``version`` (major, minor).

    Arrays in the result are read-only views of ``payload`` (no copies on the hot path).

    Raises:
        DatagramError: ``version`` for bitstreams other than 3.x/4.x, ``truncated`` or
            ``malformed`` where the payload breaks the layout, ``oversized`` for trailing bytes.
    """
    _check_version(version)
    sized = version >= (4, 1)
    r = _Reader(payload)
    frame_number = r.i32("frame number")

    n, end = r.block(sized, "marker set")
    marker_sets = []
    for _ in range(n):
        name = r.string("marker set name")
        m = r.count("marker count")
        marker_sets.append((name, r.floats(3 * m, "marker positions").reshape(m, 3)))
    if r.pos != end >= 0:
        r.check_block(end, "marker sets")

    n, end = r.block(sized, "unlabelled marker")
    unlabeled = r.floats(3 * n, "unlabelled markers").reshape(n, 3) if n else _EMPTY_F3
    if r.pos != end >= 0:
        r.check_block(end, "unlabelled markers")

    n, end = r.block(sized, "rigid body")
    bodies = _rigid_bodies(r, n, "rigid bodies")
    if r.pos != end >= 0:
        r.check_block(end, "rigid bodies")

    n, end = r.block(sized, "skeleton")
    skeletons: list[SkeletonData] | None = None
    block, floats, block_ids = _uniform_skeletons(r, n, end) if n else (_NO_BLOCK, _NO_FLOATS, ())
    if not block_ids:
        skeletons = []
        for _ in range(n):
            sk_id = r.i32("skeleton id")
            bones = _rigid_bodies(r, r.count("bone count"), "skeleton bones")
            bones.bones = True  # ids are streamed as skeleton id << 16 | bone id
            skeletons.append(SkeletonData(sk_id, bones))
    if r.pos != end >= 0:
        r.check_block(end, "skeletons")

    n_assets = 0
    if sized:
        n_assets, end = r.block(sized, "asset")
        for _ in range(n_assets):
            r.i32("asset id")
            r.need(38 * r.count("asset rigid body count"), "asset rigid bodies")
            r.need(30 * r.count("asset marker count"), "asset markers")
        r.check_block(end, "assets")

    n, end = r.block(sized, "labelled marker")
    labeled = LabeledMarkers(r.records(_LM_DTYPE, n, "labelled markers") if n else _NO_MARKERS)
    if r.pos != end >= 0:
        r.check_block(end, "labelled markers")

    counts = []
    for what in ("force plate", "device"):
        n, end = r.block(sized, what)
        for _ in range(n):
            r.i32(f"{what} id")
            for _ in range(r.count(f"{what} channel count")):
                r.need(4 * r.count(f"{what} channel frame count"), f"{what} channel data")
        if r.pos != end >= 0:
            r.check_block(end, f"{what}s")
        counts.append(n)

    tail = _TAIL_41 if sized else _TAIL_30
    if r.pos + tail.size <= r.end:
        vals = tail.unpack_from(payload, r.pos)
        r.pos += tail.size
        tc, tc_sub, timestamp, mid, rec, tx = vals[:6]
        psec, pfrac = vals[6:8] if sized else (0, 0)
        params = vals[-1]
    else:  # name the field that is cut short
        tc, tc_sub = struct.unpack_from("<II", payload, r.need(8, "timecode"))
        (timestamp,) = struct.unpack_from("<d", payload, r.need(8, "timestamp"))
        mid, rec, tx = struct.unpack_from("<QQQ", payload, r.need(24, "camera timestamps"))
        psec = pfrac = 0
        if sized:
            psec, pfrac = struct.unpack_from("<II", payload, r.need(8, "precision timestamp"))
        (params,) = struct.unpack_from("<h", payload, r.need(2, "frame params"))
    left = r.end - r.pos
    # The SDK samples read a 4-byte end-of-data tag (0) after the params; accept it or none.
    if left == 4:
        (eod,) = I32.unpack_from(payload, r.pos)
        if eod != 0:
            raise DatagramError("malformed", f"end-of-data tag is {eod}, expected 0", r.pos)
    elif left:
        raise DatagramError("oversized", f"{left} bytes after the frame params", offset=r.pos)
    return FrameOfData(
        frame_number,
        marker_sets,
        unlabeled,
        bodies,
        skeletons,
        labeled,
        int(tc),
        int(tc_sub),
        float(timestamp),
        int(mid),
        int(rec),
        int(tx),
        int(psec),
        int(pfrac),
        int(params),
        n_assets,
        counts[0],
        counts[1],
        block if block_ids else None,
        block_ids,
        floats if block_ids else None,
    )


# ------------------------------------------------------------------------------------------
# Skeletons for the bus


@dataclass(slots=True)
class _SkeletonMap:
    subject: str
    skeleton: Skeleton
    bone_ids: NDArray[np.int32]  # bone id of each node, in node order
    order: NDArray[np.int64]  # description index of each node
    to_local: WorldToLocal
    identity: bool  # nodes are in description order (no reordering per frame)
    skeleton_id: int = 0
    # The bone ids as streamed (skeleton id << 16 | bone id), as bytes: the per-frame check
    # that the bones are the described ones, in order, is one comparison.
    streamed_bytes: bytes = b""

    def __post_init__(self) -> None:
        streamed = (self.skeleton_id << 16) | self.bone_ids.astype(np.int64)
        self.streamed_bytes = streamed.astype(np.int32).tobytes()


@dataclass(slots=True)
class _BlockPlan:
    subjects: tuple[str, ...]  # subject of each skeleton of the block
    streamed: bytes  # every bone id as streamed, skeleton after skeleton
    to_local: WorldToLocal | None  # global skeleton space: all skeletons' bones at once


_MAX_PLANS = 64
_add_reduce = np.add.reduce
_WXYZ = np.array([3, 0, 1, 2])
# A bone record's floats are x y z qx qy qz qw; the bus wants w x y z then x y z.
_WXYZ_XYZ = np.array([6, 3, 4, 5, 0, 1, 2])
# From that order to WorldToLocal.buffer's columns 1-7: x y z, w x y z.
_BUFFER_ORDER = np.array([4, 5, 6, 0, 1, 2, 3])
_ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")


def _skeleton_from_bones(
    name: str, bones: list[RigidBodyDescription], basis: NDArray[np.float64] | None
) -> tuple[Skeleton, NDArray[np.int32], NDArray[np.int64]]:
    """A bus skeleton from bone descriptions (reordered so parents precede children)."""
    by_id = {b.id: i for i, b in enumerate(bones)}
    if len(by_id) != len(bones):
        raise DatagramError("malformed", f"skeleton {name!r} has duplicate bone ids")
    # Depth-first from the roots (parent id unknown, -1 or 0 in practice), children in
    # description order: parents come first whatever order the server listed them in.
    children: dict[int, list[int]] = {}
    roots = []
    for i, b in enumerate(bones):
        if b.parent_id in by_id and b.parent_id != b.id:
            children.setdefault(by_id[b.parent_id], []).append(i)
        else:
            roots.append(i)
    order: list[int] = []
    stack = list(reversed(roots))
    while stack:
        i = stack.pop()
        order.append(i)
        stack.extend(reversed(children.get(i, [])))
    if len(order) != len(bones):
        raise DatagramError("malformed", f"skeleton {name!r} has a parent cycle")
    node_of = {desc_i: k for k, desc_i in enumerate(order)}
    parents = [node_of[by_id[bones[i].parent_id]] if i not in roots else -1 for i in order]
    offsets = np.array([bones[i].offset for i in order])
    rest = np.array([bones[i].rotation for i in order])
    if basis is not None:
        rest, offsets = change_basis(rest, offsets, basis)
    names: list[str] = []
    seen: set[str] = set()
    for i in order:
        nm = bones[i].name or f"bone{bones[i].id}"
        while nm in seen:
            nm += "_"
        seen.add(nm)
        names.append(nm)
    sk = Skeleton(
        names=tuple(names),
        parents=np.array(parents),
        offsets=offsets,
        end_site=np.zeros(len(order), bool),
        channels=(_ROOT_CHANNELS,) * len(order),
        units="m",
        rest_rotations=rest,
    )
    ids = np.array([bones[i].id for i in order], dtype=np.int32)
    return sk, ids, np.array(order, dtype=np.int64)


# ------------------------------------------------------------------------------------------
# The receiver


class NatNetReceiver(Receiver):
    """Receives a NatNet stream and publishes its skeletons, rigid bodies and markers.

    Args:
        sink: where decoded data is published.
        server: the NatNet server (Motive) address for commands.
        command_port: the server's command port.
        data_port: the data port to listen on (multicast).
        multicast_group: join this group for frames (None: unicast, frames come to the command
            socket).
        interface: local address to bind the command socket and join the group on.
        skeleton_space: "local" or "global", as set in Motive's streaming settings.
        up_axis: "y" or "z", Motive's streaming up axis.
        bitstream: ask the server for this version (unicast, servers of NatNet 4+ only).
        keepalive_s: seconds between keep-alives (unicast) and reconnect attempts.
        publish_rigid_bodies: publish rigid bodies that are not skeleton bones as one-node
            subjects.
        publish_markers: publish marker sets and labelled markers.
    """

    protocol = "natnet"
    #: Publish uniform skeleton blocks with :meth:`_publish_block` (False: every skeleton takes
    #: the general path; the tests compare the two).
    fast = True

    def __init__(
        self,
        sink: BusSink,
        *,
        server: str = "127.0.0.1",
        command_port: int = DEFAULT_COMMAND_PORT,
        data_port: int = DEFAULT_DATA_PORT,
        multicast_group: str | None = None,
        interface: str = "127.0.0.1",
        skeleton_space: str = "local",
        up_axis: str = "y",
        bitstream: NatNetVersion | None = None,
        keepalive_s: float = 1.0,
        publish_rigid_bodies: bool = True,
        publish_markers: bool = True,
    ) -> None:
        super().__init__(sink)
        if skeleton_space not in ("local", "global"):
            raise SourceError(f"skeleton space must be 'local' or 'global', got {skeleton_space!r}")
        if bitstream is not None:
            _check_bitstream_option(bitstream)
        self.server = (server, int(command_port))
        self.skeleton_space = skeleton_space
        self.basis = None if up_axis == "y" else basis_rotation(up_axis, "y")
        self.axes = None if self.basis is None else AxesMap(self.basis)
        self.bitstream = bitstream
        self.keepalive_s = float(keepalive_s)
        self.publish_rigid_bodies = publish_rigid_bodies
        self.publish_markers = publish_markers
        self.version: NatNetVersion | None = bitstream
        self.server_info: ServerInfo | None = None
        self.definitions: ModelDefinitions | None = None
        self.multicast = multicast_group is not None
        self.command_sock = open_udp(interface, 0)
        self.add_socket(self.command_sock)
        self.data_sock: socket.socket | None = None
        if multicast_group is not None:
            self.data_sock = open_udp(
                interface, data_port, multicast_group=multicast_group, interface=interface
            )
            self.add_socket(self.data_sock)
        self._skeletons: dict[int, _SkeletonMap] = {}
        self._plans: dict[tuple[tuple[int, ...], int], _BlockPlan | None] = {}
        self._rigid: dict[int, tuple[str, Skeleton]] = {}
        self._marker_labels: dict[str, tuple[str, ...]] = {}
        self._rb_names: dict[int, str] = {}
        self._last_data = 0.0
        self._next_connect = 0.0
        self._next_keepalive = 0.0
        self._modeldef_due = 0.0
        self._modeldef_pending = False
        self._rate = 0.0
        self._last_ts: tuple[int, float] | None = None
        self.sink.source = f"natnet {server}:{command_port}"

    # ---- commands

    def _send(self, message: int, payload: bytes = b"") -> None:
        try:
            self.command_sock.sendto(_HEADER.pack(message, len(payload)) + payload, self.server)
        except OSError as exc:
            self._note("send", f"cannot send to {self.server[0]}:{self.server[1]}: {exc}")

    def send_connect(self) -> None:
        """Send ``NAT_CONNECT`` (the server answers with ``NAT_SERVERINFO``)."""
        # Sender block ("Ping", zeros) + connection options: subscribed-data-only flag and the
        # requested bitstream version, as the 4.x SDK client sends them.
        payload = bytearray(270)
        payload[:4] = b"Ping"
        if self.bitstream is not None:
            payload[265] = self.bitstream[0]
            payload[266] = self.bitstream[1]
        self._send(NAT_CONNECT, bytes(payload) + b"\0")

    def request_definitions(self) -> None:
        """Send ``NAT_REQUEST_MODELDEF``."""
        self._send(NAT_REQUEST_MODELDEF)
        self._modeldef_pending = True
        self._modeldef_due = time.monotonic() + 0.5

    # ---- loop hooks

    def on_tick(self, now: int) -> None:
        mono = now / 1e9
        silent = mono - self._last_data > max(self.sink.stale_after, self.keepalive_s)
        if (self.server_info is None or silent) and mono >= self._next_connect:
            # Not connected yet, or the server went quiet (restarted?): say hello again.
            self._next_connect = mono + self.keepalive_s
            self.send_connect()
        if not self.multicast and self.server_info is not None and mono >= self._next_keepalive:
            self._next_keepalive = mono + self.keepalive_s
            self._send(NAT_KEEPALIVE)
        if (
            self.server_info is not None
            and (self.definitions is None or self._modeldef_pending)
            and mono >= self._modeldef_due
        ):
            self.request_definitions()

    def on_datagram(
        self, sock: socket.socket, data: bytes, addr: tuple[str, int], now: int
    ) -> None:
        msg, payload = split_packet(data)
        if msg == NAT_FRAMEOFDATA:
            self._last_data = now / 1e9
            self._on_frame(payload, now)
        elif msg == NAT_SERVERINFO:
            self._last_data = now / 1e9
            self._on_server_info(decode_server_info(payload))
        elif msg == NAT_MODELDEF:
            if self.version is None:
                raise DatagramError("unsupported", "model definitions before server info")
            self._on_definitions(decode_model_definitions(payload, self.version))
        elif msg == NAT_RESPONSE:
            self._last_data = now / 1e9
        elif msg in (NAT_MESSAGESTRING, NAT_UNRECOGNIZED_REQUEST):
            text = payload.split(b"\0", 1)[0].decode("utf-8", "replace")
            log.info("natnet server message %d: %s", msg, text)
        else:
            raise DatagramError("unsupported", f"message id {msg} is not one a server sends")

    def _on_server_info(self, info: ServerInfo) -> None:
        first = self.server_info is None or info.natnet_version != self.server_info.natnet_version
        self.server_info = info
        if self.bitstream is None:
            self.version = (info.natnet_version[0], info.natnet_version[1])
        elif info.natnet_version[0] >= 4 and not self.multicast:
            self._send(NAT_REQUEST, f"Bitstream,{self.bitstream[0]}.{self.bitstream[1]}\0".encode())
        if first:
            log.info(
                "natnet: connected to %s %s, NatNet %s (decoding as %s)",
                info.application,
                ".".join(map(str, info.version)),
                ".".join(map(str, info.natnet_version)),
                ".".join(map(str, self.version or ())),
            )
        # A (re)connected server may have new assets: ask for the descriptions again.
        self.request_definitions()

    def _on_definitions(self, defs: ModelDefinitions) -> None:
        self._modeldef_pending = False
        self.definitions = defs
        skeletons: dict[int, _SkeletonMap] = {}
        for sd in defs.skeletons:
            sk, ids, order = _skeleton_from_bones(sd.name, sd.bones, self.basis)
            subject = subject_name(sd.name, f"skeleton{sd.id}")
            skeletons[sd.id] = _SkeletonMap(
                subject,
                sk,
                ids,
                order,
                WorldToLocal(sk.parents),
                bool((order == np.arange(len(order))).all()),
                sd.id,
            )
            self.sink.skeleton(subject, sk, rate=self._rate, description=self._describe(sd.name))
        self._skeletons = skeletons
        self._plans.clear()
        bone_names = {b.name for sd in defs.skeletons for b in sd.bones}
        self._rigid = {}
        for rb in defs.rigid_bodies:
            if rb.name in bone_names:
                continue
            sk = Skeleton(
                names=(rb.name or f"rigidbody{rb.id}",),
                parents=np.array([-1]),
                offsets=np.zeros((1, 3)),
                end_site=np.zeros(1, bool),
                channels=(_ROOT_CHANNELS,),
                units="m",
            )
            self._rigid[rb.id] = (subject_name(rb.name, f"rigidbody{rb.id}"), sk)
        self._marker_labels = {ms.name: ms.labels for ms in defs.marker_sets}
        self._rb_names = {rb.id: rb.name for rb in defs.rigid_bodies}
        self._rb_names.update({sd.id: sd.name for sd in defs.skeletons})

    def _describe(self, name: str) -> str:
        info = self.server_info
        app = f"{info.application} " if info else ""
        return f"NatNet {'.'.join(map(str, self.version or ()))} {app}{name}".strip()

    def _on_frame(self, payload: bytes, now: int) -> None:
        if self.version is None:
            raise DatagramError("unsupported", "frame before server info (version unknown)")
        frame = decode_frame(payload, self.version)
        self._update_rate(frame)
        if frame.models_changed and not self._modeldef_pending:
            self.request_definitions()
        if self.definitions is None:
            return
        capture = time.time_ns()
        if not (
            self.fast
            and frame.skeleton_block is not None
            and self._publish_block(frame, capture, now)
        ):
            for skd in frame.skeletons:
                self._publish_skeleton(skd, capture, now)
        if self.publish_rigid_bodies:
            self._publish_rigid_bodies(frame.rigid_bodies, capture, now)
        if self.publish_markers:
            self._publish_marker_sets(frame, capture, now)

    def _update_rate(self, frame: FrameOfData) -> None:
        last = self._last_ts
        self._last_ts = (frame.frame_number, frame.timestamp)
        if last is not None and frame.frame_number > last[0] and frame.timestamp > last[1]:
            rate = (frame.frame_number - last[0]) / (frame.timestamp - last[1])
            if 1.0 <= rate <= 100_000.0:
                self._rate = round(rate, 3)

    def _block_plan(self, ids: tuple[int, ...], bones: int) -> _BlockPlan | None:
        """How to publish a uniform skeleton block with skeletons ``ids`` (None: no fast way)."""
        key = (ids, bones)
        if key in self._plans:
            return self._plans[key]
        maps = [self._skeletons.get(i) for i in ids]
        plan = None
        if all(m is not None and m.identity and len(m.bone_ids) == bones for m in maps):
            ok = [m for m in maps if m is not None]
            to_local = None
            if self.skeleton_space == "global":
                parents = [
                    np.where(m.skeleton.parents >= 0, m.skeleton.parents + k * bones, -1)
                    for k, m in enumerate(ok)
                ]
                ax = self.axes
                to_local = WorldToLocal(
                    np.concatenate(parents),
                    rotation_map=None if ax is None else ax.rotation_matrix,
                    position_map=None if ax is None else ax.position_matrix,
                )
            plan = _BlockPlan(
                tuple(m.subject for m in ok), b"".join(m.streamed_bytes for m in ok), to_local
            )
        if len(self._plans) >= _MAX_PLANS:
            self._plans.clear()
        self._plans[key] = plan
        return plan

    def _publish_block(self, frame: FrameOfData, capture: int, now: int) -> bool:
        """Publish every skeleton of a uniform (S, B) block with a few array operations.

        The common case: the skeletons are the described ones, their bones streamed in
        description order. Returns False without publishing anything otherwise (or when a
        value is not finite), and the general per-skeleton path handles the frame.
        """
        block, floats = frame.skeleton_block, frame.skeleton_floats
        assert block is not None and floats is not None
        n, bones = block.shape
        plan = self._block_plan(frame.skeleton_ids, bones)
        if plan is None or block["id"].tobytes() != plan.streamed:
            return False
        total = n * bones
        # The bones' floats (x y z, qx qy qz qw) in one strided view, reordered to w x y z and
        # x y z by one gather.
        out: NDArray[np.floating] = floats[..., _WXYZ_XYZ]
        if not math.isfinite(float(_add_reduce(out, None))):
            return False  # the general path publishes the good skeletons and drops the rest
        # Finite float32 input cannot overflow the float64 math below.
        if plan.to_local is not None:
            plan.to_local.buffer[:total, 1:] = out.reshape(total, 7)[:, _BUFFER_ORDER]
            out = plan.to_local.pose().reshape(n, bones, 7)
        elif self.axes is not None:
            rot, pos = self.axes(out[..., :4], out[..., 4:])
            out = np.concatenate([rot, pos], axis=2)
        self.sink.frames(plan.subjects, out[..., :4], out[..., 4:], capture_ns=capture, now_ns=now)
        return True

    def _publish_skeleton(self, skd: SkeletonData, capture: int, now: int) -> None:
        m = self._skeletons.get(skd.id)
        bones = skd.bones
        if m is None or len(bones.raw_ids) != len(m.bone_ids):
            # A skeleton the descriptions do not know (yet): they are out of date.
            if not self._modeldef_pending:
                self.request_definitions()
            return
        if m.identity and bones.raw_ids.tobytes() == m.streamed_bytes:
            xyzw, pos = bones.rotations, bones.positions
        else:
            ids = bones.ids
            if np.array_equal(ids[m.order], m.bone_ids):
                sel = m.order
            else:
                index = {int(b): i for i, b in enumerate(ids)}
                try:
                    sel = np.array([index[int(b)] for b in m.bone_ids])
                except KeyError:
                    if not self._modeldef_pending:
                        self.request_definitions()
                    return
            xyzw, pos = bones.rotations[sel], bones.positions[sel]
        rot: NDArray[np.floating] = xyzw[:, _WXYZ]
        pos_out: NDArray[np.floating] = pos
        if self.skeleton_space == "global":
            rot, pos_out = m.to_local(rot, pos_out)
        if self.axes is not None:
            rot, pos_out = self.axes(rot, pos_out)
        self.sink.frame(m.subject, rot, pos_out, capture_ns=capture, now_ns=now)

    def _publish_rigid_bodies(self, bodies: RigidBodies, capture: int, now: int) -> None:
        for k, rb_id in enumerate(bodies.ids.tolist()):
            entry = self._rigid.get(rb_id)
            if entry is None:
                continue
            subject, sk = entry
            self.sink.skeleton(subject, sk, rate=self._rate, description=self._describe(subject))
            rot: NDArray[np.floating] = bodies.rotations[k : k + 1, _WXYZ]
            pos: NDArray[np.floating] = bodies.positions[k : k + 1]
            if self.axes is not None:
                rot, pos = self.axes(rot, pos)
            self.sink.frame(subject, rot, pos, capture_ns=capture, now_ns=now)

    def _publish_marker_sets(self, frame: FrameOfData, capture: int, now: int) -> None:
        for name, positions in frame.marker_sets:
            n = len(positions)
            if n == 0:
                continue
            labels = self._marker_labels.get(name, ())
            if len(labels) != n:
                labels = tuple(f"{name}_{i}" for i in range(n))
            pos = positions.astype(np.float64)
            if self.axes is not None:
                pos = self.axes(np.array([1.0, 0, 0, 0]), pos)[1]
            subject = subject_name(name, "markers")
            self.sink.markers(subject, labels, pos, capture_ns=capture, now_ns=now)
        lm = frame.labeled
        if len(lm.marker_ids):
            order = np.lexsort((lm.marker_ids, lm.model_ids))
            labels = tuple(
                f"{self._rb_names.get(int(a), str(int(a)))}:{int(b)}"
                for a, b in zip(lm.model_ids[order], lm.marker_ids[order], strict=True)
            )
            pos = lm.positions[order].astype(np.float64)
            if self.axes is not None:
                pos = self.axes(np.array([1.0, 0, 0, 0]), pos)[1]
            pos[lm.occluded[order]] = np.nan
            res = np.where(lm.occluded[order], -1.0, lm.residuals[order])
            self.sink.markers("labeled-markers", labels, pos, res, capture_ns=capture, now_ns=now)


def _check_bitstream_option(version: NatNetVersion) -> None:
    if tuple(version[:2]) not in SUPPORTED_VERSIONS:
        raise SourceError(
            f"NatNet bitstream {version[0]}.{version[1]} is not supported; choose one of "
            f"{', '.join(f'{a}.{b}' for a, b in SUPPORTED_VERSIONS)}"
        )
