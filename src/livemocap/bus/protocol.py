"""The livemocap bus protocol (docs/protocol.md): the only module that encodes and decodes it.

A bus message is one ZeroMQ frame: an ASCII/UTF-8 topic ``lm/<kind>/<subject>/`` followed directly
by a msgpack array whose first element is the protocol major version. Arrays of numbers travel as
msgpack ``bin`` holding raw little-endian bytes (float32 for poses and markers), never as msgpack
lists of floats.

Everything received is untrusted: :func:`decode` checks the size, the topic, the msgpack structure
(with explicit limits), the version, every field's type and every array's length, and raises
:class:`MessageError` (a :class:`~livemocap.errors.ProtocolError`) carrying a short ``reason`` code
that receivers count. :func:`check_frame` and :func:`check_markers` then check array lengths
against the skeleton or marker set a message refers to.
"""

from __future__ import annotations

import hashlib
import math
import struct
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal, TypeAlias

import msgpack
import numpy as np
from numpy.typing import ArrayLike, NDArray

from livemocap.errors import ConfigError, LivemocapError, ProtocolError
from livemocap.model import ROTATION_CHANNELS, TRANSLATION_CHANNELS, Skeleton

__all__ = [
    "CLOCKS",
    "DEFAULT_LIMITS",
    "KINDS",
    "MAX_JOINTS",
    "MAX_MARKERS",
    "MAX_MESSAGE_BYTES",
    "MAX_NAME_BYTES",
    "MAX_SUBJECTS",
    "MAX_SUBJECT_BYTES",
    "MAX_TEXT_BYTES",
    "MAX_TOPICS",
    "PROTOCOL_MAJOR",
    "PROTOCOL_MINOR",
    "PROTOCOL_VERSION",
    "SOCKET_MAX_MESSAGE_BYTES",
    "STREAM_KINDS",
    "Clock",
    "ControlReply",
    "ControlRequest",
    "Frame",
    "FrameEncoder",
    "Hello",
    "Limits",
    "MarkerSet",
    "Markers",
    "Message",
    "MessageError",
    "Scalar",
    "SkeletonMessage",
    "Stats",
    "TopicStats",
    "check_frame",
    "check_markers",
    "check_subject",
    "decode",
    "encode",
    "encode_frame",
    "encode_markers",
    "label_set_id",
    "merge_limits",
    "now_ns",
    "split_topic",
    "subscriptions",
    "topic",
]

#: Protocol major version: receivers drop messages of any other major version.
PROTOCOL_MAJOR = 1
#: Protocol minor version: additions only (new optional trailing fields, new map keys, new kinds).
PROTOCOL_MINOR = 0
#: The protocol version as text, independent of the package version.
PROTOCOL_VERSION = f"{PROTOCOL_MAJOR}.{PROTOCOL_MINOR}"

#: Largest message in bytes the protocol allows (the default and ceiling of
#: :attr:`Limits.max_message_bytes`).
MAX_MESSAGE_BYTES = 1 << 20
#: ZMQ_MAXMSGSIZE of every receiving socket: a memory cap well above any configured limit, so
#: that a message over the limit reaches Python and is dropped and counted as ``size`` one by
#: one; only one over this ceiling makes libzmq drop the sender's connection.
SOCKET_MAX_MESSAGE_BYTES = 4 * MAX_MESSAGE_BYTES
#: Most nodes (joints and End Sites) one skeleton may have.
MAX_JOINTS = 1024
#: Most markers one marker set may have.
MAX_MARKERS = 4096
#: Longest subject name in UTF-8 bytes.
MAX_SUBJECT_BYTES = 64
#: Longest joint name, marker label or short identifier in UTF-8 bytes.
MAX_NAME_BYTES = 256
#: Longest free text (descriptions, error messages) in UTF-8 bytes.
MAX_TEXT_BYTES = 4096
#: Most entries in a list that is not a joint or marker list (stats topics, hello subjects).
MAX_LIST_LEN = 4096
#: Most keys in a msgpack map.
MAX_MAP_LEN = 64
#: Ceiling of :attr:`Limits.max_subjects` (subjects one consumer tracks): bounds its memory.
MAX_SUBJECTS = 65536
#: Ceiling of :attr:`Limits.max_topics` (topics a broker caches and counts).
MAX_TOPICS = 65536

TOPIC_ROOT = b"lm/"
_MAX_KIND_BYTES = 16
# find() bounds of the kind's and the subject's closing "/" (precomputed for the hot path).
_KIND_END = 4 + _MAX_KIND_BYTES
_SUBJECT_SPAN = 2 + MAX_SUBJECT_BYTES

#: Every message kind of protocol 1.0.
KINDS = ("skeleton", "frame", "markerset", "markers", "hello", "stats", "control", "reply")
#: The per-subject data kinds (what "subscribe to one subject" subscribes to).
STREAM_KINDS = ("skeleton", "frame", "markerset", "markers")
#: Timestamp clocks: CLOCK_REALTIME (ns since the Unix epoch, comparable across synchronised
#: hosts) or CLOCK_MONOTONIC (ns since boot, comparable only on one host).
CLOCKS = ("realtime", "monotonic")
UP_AXES = ("y", "z")
# Every length unit livemocap names (transforms.axes.METRES_PER_UNIT; "cmu" is 1/0.45 inch).
UNITS = ("m", "dm", "cm", "mm", "inch", "cmu", "unknown")
_CHANNELS = frozenset(TRANSLATION_CHANNELS + ROTATION_CHANNELS)

Clock: TypeAlias = Literal["realtime", "monotonic"]
#: Values allowed in control arguments, control results and stats maps.
Scalar: TypeAlias = bool | int | float | str | None

F32 = NDArray[np.float32]
_F4 = np.dtype("<f4")
_F8 = np.dtype("<f8")
_U64 = 1 << 64
_U32 = 1 << 32
# msgpack's shortest forms of an unsigned integer below 128, 2^8, 2^16, 2^32 and 2^64:
# (marker byte, struct code).
_SEQ_WIDTHS = ((b"", "B"), (b"\xcc", "B"), (b"\xcd", "H"), (b"\xce", "I"), (b"\xcf", "Q"))
_I64_MIN = -(1 << 63)
_I64_MAX = (1 << 63) - 1

_KIND_BYTES = {k.encode("ascii"): k for k in KINDS}


class MessageError(ProtocolError):
    """A bus message broke the protocol; ``reason`` is a short code receivers count by.

    Reasons: ``size``, ``topic``, ``msgpack``, ``version``, ``schema``, ``length``,
    ``skeleton-id``, ``markerset-id``, ``unknown-kind`` (well-formed, from a newer minor version),
    ``unknown-skeleton``, ``unknown-markerset``; and one per resource limit (:class:`Limits`):
    ``size`` (message bytes), ``too-many-joints``, ``too-many-markers``, ``subject-too-long``,
    ``name-too-long``, ``text-too-long``, ``too-many-subjects``, ``too-many-topics``.
    """

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")


_LIMIT_FIELDS = {
    # field: (smallest allowed, ceiling, what)
    "max_message_bytes": (1024, MAX_MESSAGE_BYTES, "message size in bytes"),
    "max_subjects": (1, MAX_SUBJECTS, "subjects per consumer"),
    "max_topics": (1, MAX_TOPICS, "topics the broker caches and counts"),
    "max_joints": (1, MAX_JOINTS, "nodes per skeleton"),
    "max_markers": (1, MAX_MARKERS, "markers per marker set"),
    "max_subject_bytes": (1, MAX_SUBJECT_BYTES, "subject name length in UTF-8 bytes"),
    "max_name_bytes": (1, MAX_NAME_BYTES, "joint name, label, role, host length in characters"),
    "max_text_bytes": (1, MAX_TEXT_BYTES, "free text length in characters"),
}


@dataclass(frozen=True, slots=True)
class Limits:
    """Resource limits a receiver enforces; each violation is dropped and counted by reason.

    The defaults are the protocol's own limits, which are also the ceilings: a limit may be set
    lower, never higher (a receiver must accept what the protocol allows a sender to send only up
    to what it was configured for, and never more than the protocol allows).

    Attributes:
        max_message_bytes: largest message in bytes (1024 to 1 MiB); reason ``size``.
        max_subjects: subjects one consumer tracks (1 to 65536); ``too-many-subjects``.
        max_topics: topics a broker caches and counts (1 to 65536); ``too-many-topics``.
        max_joints: nodes per skeleton and frame (1 to 1024); ``too-many-joints``.
        max_markers: markers per marker set and markers message (1 to 4096);
            ``too-many-markers``.
        max_subject_bytes: subject name length in UTF-8 bytes (1 to 64); ``subject-too-long``.
        max_name_bytes: joint names, marker labels, hello role/host/software, in characters
            (1 to 256); ``name-too-long``.
        max_text_bytes: descriptions and error texts, in characters (1 to 4096);
            ``text-too-long``.

    Raises:
        ConfigError: a value is not an integer in its range (the message names the field and
            the ceiling).
    """

    max_message_bytes: int = MAX_MESSAGE_BYTES
    max_subjects: int = 1024
    max_topics: int = 4096
    max_joints: int = MAX_JOINTS
    max_markers: int = MAX_MARKERS
    max_subject_bytes: int = MAX_SUBJECT_BYTES
    max_name_bytes: int = MAX_NAME_BYTES
    max_text_bytes: int = MAX_TEXT_BYTES
    # (kind bytes, subject bytes) -> (kind, subject) of topics that passed these limits: one
    # dict lookup per message, and the subject length is checked only for a topic not seen
    # before.
    _topics: dict[tuple[bytes, bytes], tuple[str, str]] = field(
        default_factory=dict, init=False, compare=False, repr=False
    )

    def __post_init__(self) -> None:
        problems = self.problems({f: getattr(self, f) for f in _LIMIT_FIELDS})
        if problems:
            raise ConfigError("; ".join(f"{k}: {v}" for k, v in problems.items()))

    @staticmethod
    def problems(values: Mapping[str, object]) -> dict[str, str]:
        """What is wrong with each of ``values`` (field name -> value); {} when all are fine."""
        out: dict[str, str] = {}
        for name, v in values.items():
            if name not in _LIMIT_FIELDS:
                out[name] = f"unknown limit; expected one of {', '.join(_LIMIT_FIELDS)}"
                continue
            lo, hi, what = _LIMIT_FIELDS[name]
            if isinstance(v, bool) or not isinstance(v, int):
                out[name] = f"expected an integer from {lo} to {hi} ({what}), got {v!r}"[:160]
            elif v > hi:
                out[name] = (
                    f"{v} is above the protocol's ceiling of {hi} ({what}); "
                    "a limit may only be lowered"
                )
            elif v < lo:
                out[name] = f"expected an integer from {lo} to {hi} ({what}), got {v}"
        return out

    @staticmethod
    def fields() -> dict[str, tuple[int, int, str]]:
        """Every limit: name -> (smallest allowed, ceiling, what it limits)."""
        return dict(_LIMIT_FIELDS)


#: The protocol's own limits (also the ceilings).
DEFAULT_LIMITS = Limits()


def merge_limits(
    limits: Limits | None,
    *,
    max_message_bytes: int | None = None,
    max_subjects: int | None = None,
    max_topics: int | None = None,
) -> Limits:
    """``limits`` (default the protocol's) with the single limits given as arguments replaced.

    Raises:
        ConfigError: a value is out of its range (above the protocol's ceiling, say).
    """
    base = limits or DEFAULT_LIMITS
    changes: dict[str, Any] = {
        k: v
        for k, v in (
            ("max_message_bytes", max_message_bytes),
            ("max_subjects", max_subjects),
            ("max_topics", max_topics),
        )
        if v is not None
    }
    return replace(base, **changes) if changes else base


def now_ns(clock: Clock = "realtime") -> int:
    """The current time in ns on ``clock`` ("realtime" or "monotonic")."""
    return time.time_ns() if clock == "realtime" else time.monotonic_ns()


# --------------------------------------------------------------------------------------------
# Message types


@dataclass(slots=True, eq=False)
class SkeletonMessage:
    """A subject's skeleton in its rest pose (kind ``skeleton``).

    Attributes:
        subject: the subject name.
        skeleton: the joint tree; ``skeleton.content_id() == skeleton_id``.
        skeleton_id: 16 hex chars, the content hash frames refer to.
        up_axis: "y" or "z", the world up axis of the rest pose and of root translations.
        rate: nominal frames per second (0 when unknown).
        description: free text naming the source (file, device).
        source: the sending publisher's 64-bit instance id.
        publish_ns: publish time in ns on ``clock``.
        clock: "realtime" or "monotonic".
        received_ns: receive time in ns on ``clock`` (0 unless set by a subscriber).
    """

    subject: str
    skeleton: Skeleton
    skeleton_id: str
    up_axis: str = "y"
    rate: float = 0.0
    description: str = ""
    source: int = 0
    publish_ns: int = 0
    clock: Clock = "realtime"
    received_ns: int = 0


class Frame:
    """One pose of one subject (kind ``frame``).

    Attributes:
        subject: the subject name.
        skeleton_id: id of the skeleton the arrays follow (J nodes, End Sites included).
        source: the sending publisher's 64-bit instance id.
        seq: uint64 sequence number, +1 per frame of this subject from this source.
        capture_ns: capture time of the pose in ns on ``clock``.
        publish_ns: publish time in ns on ``clock``.
        clock: "realtime" or "monotonic".
        root: (3,) float32 local translation of node 0 in skeleton units (world up per skeleton).
        rotations: (J, 4) float32 local rotations, w, x, y, z (identity for End Sites).
        translations: (J, 3) float32 local translations in skeleton units, or None (then every
            node but node 0 keeps its rest offset).
        n_joints: J.
        received_ns: receive time in ns on ``clock`` (0 unless set by a subscriber).

    The arrays of a received frame are read-only views of the received bytes, made on first
    access: a subscriber that skips a frame for a newer one never pays for them.
    """

    __slots__ = ("_root", "_rot", "_trans", "capture_ns", "clock", "n_joints", "publish_ns",
                 "received_ns", "seq", "skeleton_id", "source", "subject")  # fmt: skip

    def __init__(
        self,
        subject: str,
        skeleton_id: str,
        source: int,
        seq: int,
        capture_ns: int,
        publish_ns: int,
        clock: Clock,
        root: ArrayLike | bytes,
        rotations: ArrayLike | bytes,
        translations: ArrayLike | bytes | None = None,
        received_ns: int = 0,
    ) -> None:
        self.subject = subject
        self.skeleton_id = skeleton_id
        self.source = source
        self.seq = seq
        self.capture_ns = capture_ns
        self.publish_ns = publish_ns
        self.clock: Clock = clock
        self.received_ns = received_ns
        # Raw little-endian float32 bytes (as received) or arrays (as given).
        self._root: bytes | F32 = root if type(root) is bytes else np.asarray(root, _F4)
        self._rot: bytes | F32 = (
            rotations if type(rotations) is bytes else np.asarray(rotations, _F4).reshape(-1, 4)
        )
        self._trans: bytes | F32 | None = (
            translations
            if translations is None or type(translations) is bytes
            else np.asarray(translations, _F4).reshape(-1, 3)
        )
        r = self._rot
        self.n_joints = len(r) >> 4 if type(r) is bytes else len(r)

    @property
    def root(self) -> F32:
        r = self._root
        if type(r) is bytes:
            r = self._root = np.ndarray((3,), _F4, r)
        return r  # type: ignore[return-value]

    @property
    def rotations(self) -> F32:
        r = self._rot
        if type(r) is bytes:
            r = self._rot = np.ndarray((self.n_joints, 4), _F4, r)
        return r  # type: ignore[return-value]

    @property
    def translations(self) -> F32 | None:
        t = self._trans
        if type(t) is bytes:
            t = self._trans = np.ndarray((self.n_joints, 3), _F4, t)
        return t  # type: ignore[return-value]

    @classmethod
    def _wire(
        cls,
        subject: str,
        skeleton_id: str,
        source: int,
        seq: int,
        capture_ns: int,
        publish_ns: int,
        clock: Clock,
        root: bytes,
        rotations: bytes,
        translations: bytes | None,
    ) -> Frame:
        # The decoder's constructor: fields already checked, arrays still bytes.
        f = cls.__new__(cls)
        f.subject = subject
        f.skeleton_id = skeleton_id
        f.source = source
        f.seq = seq
        f.capture_ns = capture_ns
        f.publish_ns = publish_ns
        f.clock = clock
        f.received_ns = 0
        f._root = root
        f._rot = rotations
        f._trans = translations
        f.n_joints = len(rotations) >> 4
        return f

    def __repr__(self) -> str:
        return (
            f"Frame(subject={self.subject!r}, skeleton_id={self.skeleton_id!r}, "
            f"seq={self.seq}, joints={self.n_joints}, clock={self.clock!r}, "
            f"capture_ns={self.capture_ns}, publish_ns={self.publish_ns})"
        )


@dataclass(slots=True, eq=False)
class MarkerSet:
    """The labels of a subject's marker stream (kind ``markerset``).

    Attributes:
        subject: the subject name.
        labels: (P,) marker labels.
        label_set_id: 16 hex chars, :func:`label_set_id` of labels and units.
        units: length unit of positions and residuals.
        rate: nominal frames per second (0 when unknown).
        description: free text naming the source.
        source, publish_ns, clock, received_ns: as in :class:`SkeletonMessage`.
    """

    subject: str
    labels: tuple[str, ...]
    label_set_id: str
    units: str = "mm"
    rate: float = 0.0
    description: str = ""
    source: int = 0
    publish_ns: int = 0
    clock: Clock = "realtime"
    received_ns: int = 0


@dataclass(slots=True, eq=False)
class Markers:
    """One frame of marker positions (kind ``markers``).

    Attributes:
        subject: the subject name.
        label_set_id: id of the marker set (P labels) the arrays follow.
        source, seq, capture_ns, publish_ns, clock: as in :class:`Frame`.
        positions: (P, 3) float32 positions in the marker set's units, NaN where occluded.
        residuals: (P,) float32 residuals in the same units, -1 where invalid; or None.
        cameras: (P,) uint8 bit mask of the cameras that saw each marker; or None.
        received_ns: receive time in ns on ``clock`` (0 unless set by a subscriber).
    """

    subject: str
    label_set_id: str
    source: int
    seq: int
    capture_ns: int
    publish_ns: int
    clock: Clock
    positions: F32
    residuals: F32 | None = None
    cameras: NDArray[np.uint8] | None = None
    received_ns: int = 0


@dataclass(slots=True, eq=False)
class Hello:
    """A process announcing itself on the bus (kind ``hello``; subject slot = ``name``).

    Attributes:
        name: the process's bus name.
        role: "publisher", "broker", "subscriber", ...
        protocol: protocol version text it speaks ("1.0").
        software: "livemocap <package version>" or another implementation's name.
        host: host name.
        pid: process id.
        started_ns: start time in ns on ``clock``.
        subjects: subjects it publishes.
        interval: seconds between its announcements (0 if it does not repeat them).
        source, publish_ns, clock, received_ns: as in :class:`SkeletonMessage`.
    """

    name: str
    role: str
    protocol: str
    software: str
    host: str
    pid: int
    started_ns: int
    subjects: tuple[str, ...] = ()
    interval: float = 0.0
    source: int = 0
    publish_ns: int = 0
    clock: Clock = "realtime"
    received_ns: int = 0


@dataclass(slots=True, eq=False)
class TopicStats:
    """Traffic of one topic as a broker saw it.

    Attributes:
        kind, subject: the topic.
        messages: messages seen since the broker started (for cached kinds: valid ones).
        bytes: bytes of those messages.
        rate_hz: messages per second over the last stats interval.
        age_s: seconds since the last one.
        latency_p50_us, latency_p99_us: publish-to-broker latency in microseconds over recent
            sampled frames or markers (-1 when there is no sample).
    """

    kind: str
    subject: str
    messages: int
    bytes: int
    rate_hz: float
    age_s: float
    latency_p50_us: float = -1.0
    latency_p99_us: float = -1.0


@dataclass(slots=True, eq=False)
class Stats:
    """A broker's counters (kind ``stats``; subject slot = broker ``name``).

    Attributes:
        name: the broker's name.
        protocol, software, host, pid: as in :class:`Hello`.
        uptime_s: seconds since the broker started.
        producers: producer connections now open (frontend).
        consumers: consumer connections now open (backend).
        received: messages received on the frontend (producers, plus the broker's own cache
            replays and stats).
        forwarded: messages sent on the backend (to every matching consumer counts once).
        received_bytes, forwarded_bytes: the same in bytes.
        rejected: messages the cache refused to keep, by reason code (they were still
            forwarded: consumers validate everything).
        auth_failures: handshakes refused (wrong or missing CURVE keys).
        topics: per-topic traffic (cached kinds, frames and markers).
        source, publish_ns, clock, received_ns: as in :class:`SkeletonMessage`.
    """

    name: str
    protocol: str
    software: str
    host: str
    pid: int
    uptime_s: float
    producers: int
    consumers: int
    received: int
    forwarded: int
    received_bytes: int = 0
    forwarded_bytes: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    auth_failures: int = 0
    topics: list[TopicStats] = field(default_factory=list)
    source: int = 0
    publish_ns: int = 0
    clock: Clock = "realtime"
    received_ns: int = 0


@dataclass(slots=True, eq=False)
class ControlRequest:
    """A request on a REQ/REP control channel (kind ``control``; subject slot = ``target``).

    Attributes:
        target: the subject or process the request is for.
        op: operation name (e.g. "pause", "seek"), 1-64 chars.
        args: operation arguments, scalar values only.
    """

    target: str
    op: str
    args: dict[str, Scalar] = field(default_factory=dict)


@dataclass(slots=True, eq=False)
class ControlReply:
    """The reply to a :class:`ControlRequest` (kind ``reply``; subject slot = ``target``).

    Attributes:
        target: as in the request.
        ok: whether the request was carried out.
        error: why not ("" when ok).
        result: result values, scalar only.
    """

    target: str
    ok: bool
    error: str = ""
    result: dict[str, Scalar] = field(default_factory=dict)


Message: TypeAlias = (
    SkeletonMessage | Frame | MarkerSet | Markers | Hello | Stats | ControlRequest | ControlReply
)

# --------------------------------------------------------------------------------------------
# Topics

_TOPIC_CACHE: dict[tuple[str, str], bytes] = {}
_SUBJECT_CACHE: dict[bytes, str] = {}
_CACHE_LIMIT = 4096
# How far past the subject limit split_topic looks for the '/' of an over-long subject.
_LONG_SUBJECT_SEARCH = 4096


def check_subject(subject: str) -> str:
    """Return ``subject`` if it is a valid subject name, else raise :class:`MessageError`.

    A subject is 1-64 UTF-8 bytes of printable characters without "/" and without leading or
    trailing whitespace.
    """
    if not isinstance(subject, str):
        raise MessageError("topic", f"subject must be a string, got {type(subject).__name__}")
    raw = subject.encode("utf-8", "surrogatepass")
    if not 0 < len(raw) <= MAX_SUBJECT_BYTES:
        raise MessageError(
            "topic", f"subject must be 1-{MAX_SUBJECT_BYTES} UTF-8 bytes, got {len(raw)}"
        )
    if "/" in subject or not subject.isprintable() or subject != subject.strip():
        raise MessageError(
            "topic",
            f"subject {subject!r} must be printable, without '/' or leading/trailing spaces",
        )
    return subject


def topic(kind: str, subject: str) -> bytes:
    """The topic bytes ``lm/<kind>/<subject>/`` that start every message of that kind/subject."""
    key = (kind, subject)
    t = _TOPIC_CACHE.get(key)
    if t is None:
        if kind not in KINDS:
            raise MessageError("unknown-kind", f"kind {kind!r} is not one of {KINDS}")
        check_subject(subject)
        t = TOPIC_ROOT + kind.encode("ascii") + b"/" + subject.encode("utf-8") + b"/"
        if len(_TOPIC_CACHE) >= _CACHE_LIMIT:
            _TOPIC_CACHE.clear()
        _TOPIC_CACHE[key] = t
    return t


def subscriptions(
    kinds: Iterable[str] | None = None, subjects: Iterable[str] | None = None
) -> list[bytes]:
    """ZeroMQ subscription prefixes for some kinds and/or subjects.

    ``kinds=None, subjects=None`` subscribes to everything on the socket (``b""``: anything
    that is not a livemocap message is then counted as rejected); kinds only to every subject of
    those kinds (``lm/frame/``); subjects only to every stream kind of those subjects; both to
    the product.
    """
    kind_list = list(KINDS if kinds is None else kinds)
    for k in kind_list:
        if k not in KINDS:
            raise MessageError("unknown-kind", f"kind {k!r} is not one of {KINDS}")
    if subjects is None:
        if kinds is None:
            return [b""]
        return [TOPIC_ROOT + k.encode("ascii") + b"/" for k in kind_list]
    if kinds is None:
        kind_list = list(STREAM_KINDS)
    return [topic(k, s) for s in subjects for k in kind_list]


def split_topic(message: bytes) -> tuple[str, str, int]:
    """Parse a message's topic: returns ``(kind, subject, body_offset)``.

    Raises:
        MessageError: ``topic`` if malformed, ``unknown-kind`` if well-formed but not a kind of
            this protocol version.
    """
    if not message.startswith(TOPIC_ROOT):
        raise MessageError("topic", f"message does not start with {TOPIC_ROOT!r}")
    i = message.find(b"/", 3, 4 + _MAX_KIND_BYTES)
    if i < 4:
        raise MessageError("topic", "no '<kind>/' after 'lm/' (kind is 1-16 lowercase letters)")
    j = message.find(b"/", i + 1, i + 2 + MAX_SUBJECT_BYTES)
    if j <= i + 1:
        if j < 0 and message.find(b"/", i + 2, i + 2 + _LONG_SUBJECT_SEARCH) > 0:
            raise MessageError(
                "subject-too-long", f"subject over the protocol's {MAX_SUBJECT_BYTES} bytes"
            )
        raise MessageError(
            "topic", f"no '<subject>/' after the kind (subject is 1-{MAX_SUBJECT_BYTES} bytes)"
        )
    kind_b = message[3:i]
    kind = _KIND_BYTES.get(kind_b)
    subject_b = message[i + 1 : j]
    subject = _SUBJECT_CACHE.get(subject_b)
    if subject is None:
        try:
            subject = check_subject(subject_b.decode("utf-8"))
        except UnicodeDecodeError:
            raise MessageError("topic", "subject is not valid UTF-8") from None
        if len(_SUBJECT_CACHE) >= _CACHE_LIMIT:
            _SUBJECT_CACHE.clear()
        _SUBJECT_CACHE[subject_b] = subject
    if kind is None:
        if kind_b.isalpha() and kind_b.islower():
            raise MessageError("unknown-kind", f"kind {kind_b.decode('ascii')!r} is not known")
        raise MessageError("topic", f"kind {kind_b[:16]!r} is not lowercase letters")
    return kind, subject, j + 1


# --------------------------------------------------------------------------------------------
# Encoding

_local = threading.local()


def _pack(obj: object) -> bytes:
    # A Packer per thread: reusing one is ~2x faster than msgpack.packb, but it is not
    # thread-safe.
    packer = getattr(_local, "packer", None)
    if packer is None:
        packer = msgpack.Packer(use_bin_type=True, datetime=False)
        _local.packer = packer
    out: bytes = packer.pack(obj)
    return out


def _finish(kind: str, subject: str, body: list[object]) -> bytes:
    msg = topic(kind, subject) + _pack(body)
    if len(msg) > MAX_MESSAGE_BYTES:
        raise MessageError(
            "size", f"{kind} message of {len(msg)} bytes exceeds {MAX_MESSAGE_BYTES} bytes"
        )
    return msg


def _f32(a: ArrayLike, shape: tuple[int, ...], what: str) -> bytes:
    arr = np.asarray(a, dtype=_F4, order="C")
    if arr.shape != shape:
        raise MessageError("length", f"{what} must have shape {shape}, got {arr.shape}")
    return arr.tobytes()


_ROOT_SHAPE = (3,)


def _f32_into(a: ArrayLike, shape: tuple[int, ...], buf: F32, subject: str, what: str) -> bytes:
    """Little-endian float32 bytes of ``a``, which must have ``shape`` (``buf``'s).

    numpy float32 or float64 arrays of that shape (what sources pass) take a shortcut: float64
    is cast into ``buf``, about half the cost of np.asarray's conversion (the bytes are copied
    out, so reusing it is safe); anything else is converted by np.asarray.
    """
    if type(a) is np.ndarray and a.shape == shape:
        if a.dtype is _F4:
            return a.tobytes()
        if a.dtype is _F8:
            buf[...] = a
            return buf.tobytes()
    arr = np.asarray(a, dtype=_F4, order="C")
    if arr.shape != shape:
        raise MessageError("length", f"{subject!r}: {what} must be {shape}, got {arr.shape}")
    return arr.tobytes()


def _check_clock(clock: str) -> None:
    if clock not in CLOCKS:
        raise MessageError("schema", f"clock must be one of {CLOCKS}, got {clock!r}")


def encode_frame(
    subject: str,
    skeleton_id: str,
    *,
    source: int,
    seq: int,
    capture_ns: int,
    publish_ns: int,
    clock: Clock,
    root: ArrayLike,
    rotations: ArrayLike,
    translations: ArrayLike | None = None,
) -> bytes:
    """Encode a ``frame`` message.

    Args:
        subject: subject name.
        skeleton_id: the skeleton's ``content_id()``.
        source: publisher instance id (uint64).
        seq: sequence number (uint64).
        capture_ns, publish_ns: timestamps in ns on ``clock``.
        clock: "realtime" or "monotonic".
        root: (3,) translation of node 0 in skeleton units.
        rotations: (J, 4) local rotations w, x, y, z (sent as float32).
        translations: optional (J, 3) local translations in skeleton units (sent as float32).
    """
    rot = np.asarray(rotations, dtype=_F4, order="C")
    shape = rot.shape
    if len(shape) != 2 or shape[1] != 4 or not 0 < shape[0] <= MAX_JOINTS:
        raise MessageError(
            "length", f"rotations must be (J, 4) with J <= {MAX_JOINTS}, got {shape}"
        )
    trans = None if translations is None else _f32(translations, (shape[0], 3), "translations")
    if clock != "realtime" and clock != "monotonic":
        _check_clock(clock)
    body = [
        PROTOCOL_MAJOR,
        skeleton_id,
        source,
        seq,
        capture_ns,
        publish_ns,
        clock,
        _f32(root, (3,), "root"),
        rot.tobytes(),
        trans,
    ]
    msg = topic("frame", subject) + _pack(body)
    if len(msg) > MAX_MESSAGE_BYTES:
        raise MessageError("size", f"frame of {len(msg)} bytes exceeds {MAX_MESSAGE_BYTES} bytes")
    return msg


class FrameEncoder:
    """Encodes the frames of one subject, fast: topic, skeleton id, source and clock fixed.

    Not thread-safe (it owns a msgpack packer and conversion buffers); use one per thread.

    Args:
        subject: subject name.
        skeleton_id: the skeleton's ``content_id()``.
        n_joints: J, the skeleton's node count (End Sites included).
        source: publisher instance id (uint64).
        clock: clock of the timestamps.
        rest_root: (3,) translation of node 0 that :meth:`encode` sends when given no root
            (the skeleton's rest offset of node 0), in skeleton units; None (the default): a
            root must always be given.
    """

    def __init__(
        self,
        subject: str,
        skeleton_id: str,
        n_joints: int,
        *,
        source: int,
        clock: Clock,
        rest_root: ArrayLike | None = None,
    ) -> None:
        if not 0 < n_joints <= MAX_JOINTS:
            raise MessageError("length", f"a skeleton has 1-{MAX_JOINTS} nodes, got {n_joints}")
        _check_clock(clock)
        self.topic = topic("frame", subject)
        self.subject = subject
        self.skeleton_id = _hex_id(skeleton_id, "skeleton id")
        self.n_joints = n_joints
        self.source = _uint64(source, "source")
        self.clock: Clock = clock
        self._rot_shape = (n_joints, 4)
        self._trans_shape = (n_joints, 3)
        self._rest_root = None if rest_root is None else _f32(rest_root, (3,), "rest root")
        # float64 rotations and roots are cast into these (see _f32_into).
        self._rot_buf = np.empty(self._rot_shape, _F4)
        self._root_buf = np.empty(3, _F4)
        self._packer = msgpack.Packer(use_bin_type=True, datetime=False)
        self._mid = self._rot_head = self._trans_head = b""
        self._layouts = self._struct_layouts()

    def _struct_layouts(self) -> list[tuple[bytes, struct.Struct, struct.Struct]] | None:
        """Per width of the msgpack seq field: the constant bytes before seq, and one
        ``struct`` layout of the whole message each without and with translations.

        The usual frame (timestamps of 2^32 ns and more, as both clocks give) is then one
        ``struct.pack`` call instead of a list packed by msgpack, with the same bytes: msgpack
        writes every integer in its shortest form, and the timestamps' is uint64. None (packer
        only) if the fixed fields cannot be packed (a source over 64 bits: encode says so).
        """
        pk = self._packer
        n = self.n_joints
        try:
            head = (
                self.topic
                + b"\x9a"  # array of 10
                + pk.pack(PROTOCOL_MAJOR)
                + pk.pack(self.skeleton_id)
                + pk.pack(self.source)
            )
        except (OverflowError, TypeError, ValueError):
            return None
        mid = pk.pack(self.clock) + b"\xc4\x0c"  # then the 12 bytes of root
        rot_head = pk.pack(bytes(16 * n))[: -16 * n]
        trans_head = pk.pack(bytes(12 * n))[: -12 * n]
        rest = f"BQBQ{len(mid)}s12s{len(rot_head)}s{16 * n}s"
        out = []
        for marker, code in _SEQ_WIDTHS:
            first = f">{len(head) + len(marker)}s{code}{rest}"
            out.append(
                (
                    head + marker,
                    struct.Struct(first + "B"),  # translations nil (0xc0)
                    struct.Struct(first + f"{len(trans_head)}s{12 * n}s"),
                )
            )
        self._mid, self._rot_head, self._trans_head = mid, rot_head, trans_head
        return out

    def encode(
        self,
        seq: int,
        capture_ns: int,
        publish_ns: int,
        root: ArrayLike | None,
        rotations: ArrayLike,
        translations: ArrayLike | None = None,
    ) -> bytes:
        """One frame message (see :func:`encode_frame` for units and shapes).

        ``root`` None sends ``rest_root`` (an error without one). J <= MAX_JOINTS keeps every
        frame far below the size cap, so no size check is needed.
        """
        rot_bytes = _f32_into(rotations, self._rot_shape, self._rot_buf, self.subject, "rotations")
        if root is None:
            if self._rest_root is None:
                raise MessageError(
                    "length", f"{self.subject!r}: root must be (3,); this encoder has no rest root"
                )
            root_bytes = self._rest_root
        else:
            root_bytes = _f32_into(root, _ROOT_SHAPE, self._root_buf, self.subject, "root")
        trans = None
        if translations is not None:
            trans = _f32(translations, self._trans_shape, "translations")
        layouts = self._layouts
        if (
            layouts is not None
            and type(seq) is int
            and type(capture_ns) is int
            and type(publish_ns) is int
            and 0 <= seq < _U64
            and _U32 <= capture_ns < _U64
            and _U32 <= publish_ns < _U64
        ):
            if seq < 128:
                head, nil, full = layouts[0]
            elif seq < 256:
                head, nil, full = layouts[1]
            elif seq < 65536:
                head, nil, full = layouts[2]
            elif seq < _U32:
                head, nil, full = layouts[3]
            else:
                head, nil, full = layouts[4]
            mid, rot_head = self._mid, self._rot_head
            if trans is None:
                return nil.pack(head, seq, 0xCF, capture_ns, 0xCF, publish_ns, mid, root_bytes,
                                rot_head, rot_bytes, 0xC0)  # fmt: skip
            return full.pack(head, seq, 0xCF, capture_ns, 0xCF, publish_ns, mid, root_bytes,
                             rot_head, rot_bytes, self._trans_head, trans)  # fmt: skip
        body = [PROTOCOL_MAJOR, self.skeleton_id, self.source, seq, capture_ns, publish_ns,
                self.clock, root_bytes, rot_bytes, trans]  # fmt: skip
        out: bytes = self.topic + self._packer.pack(body)
        return out


def encode_markers(
    subject: str,
    label_set_id: str,
    *,
    source: int,
    seq: int,
    capture_ns: int,
    publish_ns: int,
    clock: Clock,
    positions: ArrayLike,
    residuals: ArrayLike | None = None,
    cameras: ArrayLike | None = None,
) -> bytes:
    """Encode a ``markers`` message.

    Args:
        subject: subject name.
        label_set_id: :func:`label_set_id` of the marker set.
        source, seq, capture_ns, publish_ns, clock: as in :func:`encode_frame`.
        positions: (P, 3) positions in the marker set's units, NaN where occluded.
        residuals: optional (P,) residuals, -1 where invalid.
        cameras: optional (P,) uint8 camera bit masks.
    """
    pos = np.ascontiguousarray(positions, dtype="<f4")
    if pos.ndim != 2 or pos.shape[1] != 3 or not 0 < pos.shape[0] <= MAX_MARKERS:
        raise MessageError(
            "length", f"positions must be (P, 3) with P <= {MAX_MARKERS}, got {pos.shape}"
        )
    n = pos.shape[0]
    res = None if residuals is None else _f32(residuals, (n,), "residuals")
    cams = None
    if cameras is not None:
        c = np.ascontiguousarray(cameras, dtype=np.uint8)
        if c.shape != (n,):
            raise MessageError("length", f"cameras must have shape ({n},), got {c.shape}")
        cams = c.tobytes()
    _check_clock(clock)
    body = [PROTOCOL_MAJOR, label_set_id, source, seq, capture_ns, publish_ns, clock,
            pos.tobytes(), res, cams]  # fmt: skip
    return _finish("markers", subject, body)


def label_set_id(labels: Sequence[str], units: str) -> str:
    """16 hex chars identifying a list of marker labels in a unit (sha1 of both)."""
    h = hashlib.sha1()
    h.update("\0".join(labels).encode("utf-8"))
    h.update(b"\1")
    h.update(units.encode("utf-8"))
    return h.hexdigest()[:16]


def _encode_skeleton(m: SkeletonMessage) -> bytes:
    sk = m.skeleton
    if not 0 < sk.n_joints <= MAX_JOINTS:
        raise MessageError("length", f"a skeleton has 1-{MAX_JOINTS} nodes, got {sk.n_joints}")
    if m.up_axis not in UP_AXES:
        raise MessageError("schema", f"up axis must be one of {UP_AXES}, got {m.up_axis!r}")
    if sk.units not in UNITS:
        raise MessageError("schema", f"units must be one of {UNITS}, got {sk.units!r}")
    _check_clock(m.clock)
    if m.skeleton_id != sk.content_id():
        raise MessageError(
            "skeleton-id", f"skeleton id {m.skeleton_id} is not the skeleton's content id"
        )
    body = {
        "id": m.skeleton_id,
        "source": m.source,
        "t_publish": m.publish_ns,
        "clock": m.clock,
        "names": list(sk.names),
        "parents": sk.parents.astype("<i4").tobytes(),
        "offsets": sk.offsets.astype("<f8").tobytes(),
        "rest": sk.rest_rotations.astype("<f8").tobytes(),
        "end_site": sk.end_site.astype(np.uint8).tobytes(),
        "channels": [list(c) for c in sk.channels],
        "units": sk.units,
        "up": m.up_axis,
        "rate": float(m.rate),
        "description": m.description,
    }
    return _finish("skeleton", m.subject, [PROTOCOL_MAJOR, body])


def _encode_markerset(m: MarkerSet) -> bytes:
    if not 0 < len(m.labels) <= MAX_MARKERS:
        raise MessageError(
            "length", f"a marker set has 1-{MAX_MARKERS} labels, got {len(m.labels)}"
        )
    _check_clock(m.clock)
    body = {
        "id": m.label_set_id,
        "source": m.source,
        "t_publish": m.publish_ns,
        "clock": m.clock,
        "labels": list(m.labels),
        "units": m.units,
        "rate": float(m.rate),
        "description": m.description,
    }
    return _finish("markerset", m.subject, [PROTOCOL_MAJOR, body])


def _encode_hello(m: Hello) -> bytes:
    _check_clock(m.clock)
    body = {
        "source": m.source,
        "t_publish": m.publish_ns,
        "clock": m.clock,
        "role": m.role,
        "protocol": m.protocol,
        "software": m.software,
        "host": m.host,
        "pid": m.pid,
        "t_start": m.started_ns,
        "subjects": list(m.subjects),
        "interval": float(m.interval),
    }
    return _finish("hello", m.name, [PROTOCOL_MAJOR, body])


def _encode_stats(m: Stats) -> bytes:
    _check_clock(m.clock)
    topics = [
        {
            "kind": t.kind,
            "subject": t.subject,
            "messages": t.messages,
            "bytes": t.bytes,
            "rate": float(t.rate_hz),
            "age": float(t.age_s),
            "p50_us": float(t.latency_p50_us),
            "p99_us": float(t.latency_p99_us),
        }
        for t in m.topics[:MAX_LIST_LEN]
    ]
    body = {
        "source": m.source,
        "t_publish": m.publish_ns,
        "clock": m.clock,
        "protocol": m.protocol,
        "software": m.software,
        "host": m.host,
        "pid": m.pid,
        "uptime": float(m.uptime_s),
        "producers": m.producers,
        "consumers": m.consumers,
        "received": m.received,
        "forwarded": m.forwarded,
        "received_bytes": m.received_bytes,
        "forwarded_bytes": m.forwarded_bytes,
        "rejected": dict(list(m.rejected.items())[:MAX_MAP_LEN]),
        "auth_failures": m.auth_failures,
        "topics": topics,
    }
    return _finish("stats", m.name, [PROTOCOL_MAJOR, body])


def _encode_control(m: ControlRequest) -> bytes:
    return _finish("control", m.target, [PROTOCOL_MAJOR, {"op": m.op, "args": dict(m.args)}])


def _encode_reply(m: ControlReply) -> bytes:
    body = {"ok": bool(m.ok), "error": m.error, "result": dict(m.result)}
    return _finish("reply", m.target, [PROTOCOL_MAJOR, body])


def encode(message: Message) -> bytes:
    """Encode any message object into the bytes of one ZeroMQ frame.

    Raises:
        MessageError: a field is out of range or the message would exceed the size cap.
    """
    if isinstance(message, Frame):
        return encode_frame(
            message.subject,
            message.skeleton_id,
            source=message.source,
            seq=message.seq,
            capture_ns=message.capture_ns,
            publish_ns=message.publish_ns,
            clock=message.clock,
            root=message.root,
            rotations=message.rotations,
            translations=message.translations,
        )
    if isinstance(message, Markers):
        return encode_markers(
            message.subject,
            message.label_set_id,
            source=message.source,
            seq=message.seq,
            capture_ns=message.capture_ns,
            publish_ns=message.publish_ns,
            clock=message.clock,
            positions=message.positions,
            residuals=message.residuals,
            cameras=message.cameras,
        )
    if isinstance(message, SkeletonMessage):
        return _encode_skeleton(message)
    if isinstance(message, MarkerSet):
        return _encode_markerset(message)
    if isinstance(message, Hello):
        return _encode_hello(message)
    if isinstance(message, Stats):
        return _encode_stats(message)
    if isinstance(message, ControlRequest):
        return _encode_control(message)
    if isinstance(message, ControlReply):
        return _encode_reply(message)
    raise TypeError(f"not a bus message: {type(message).__name__}")


# --------------------------------------------------------------------------------------------
# Decoding

_UNPACK_ERRORS = (ValueError, TypeError, msgpack.UnpackException)
# Messages up to this size are split into topic parts and a body copy (cheaper than a view);
# larger ones only have their head split and their body viewed.
_SPLIT_BYTES = 4096


def _schema(detail: str) -> MessageError:
    return MessageError("schema", detail)


def _uint64(v: object, what: str) -> int:
    if type(v) is not int or v < 0:
        raise _schema(f"{what} must be an unsigned integer, got {_show(v)}")
    return v


def _int64(v: object, what: str) -> int:
    if type(v) is not int or not _I64_MIN <= v <= _I64_MAX:
        raise _schema(f"{what} must be a signed 64-bit integer (ns), got {_show(v)}")
    return v


def _clock(v: object) -> Clock:
    if v == "realtime":
        return "realtime"
    if v == "monotonic":
        return "monotonic"
    raise _schema(f"clock must be one of {CLOCKS}, got {_show(v)}")


def _text(
    v: object,
    what: str,
    limit: int = MAX_TEXT_BYTES,
    *,
    empty: bool = True,
    reason: str = "schema",
) -> str:
    if type(v) is not str:
        raise _schema(f"{what} must be a string, got {_show(v)}")
    if len(v) > limit:
        raise MessageError(reason, f"{what} must be at most {limit} characters, got {len(v)}")
    if not empty and not v:
        raise _schema(f"{what} must not be empty")
    return v


def _name(v: object, what: str, lim: Limits) -> str:
    return _text(v, what, lim.max_name_bytes, reason="name-too-long")


def _description(v: object, what: str, lim: Limits) -> str:
    return _text(v, what, lim.max_text_bytes, reason="text-too-long")


def _hex_id(v: object, what: str) -> str:
    if type(v) is not str or len(v) != 16:
        raise _schema(f"{what} must be 16 hex characters, got {_show(v)}")
    return v


def _number(v: object, what: str) -> float:
    if type(v) not in (int, float) or not math.isfinite(v):  # type: ignore[arg-type]
        raise _schema(f"{what} must be a finite number, got {_show(v)}")
    return float(v)  # type: ignore[arg-type]


def _bin(v: object, what: str) -> bytes:
    if type(v) is not bytes:
        raise _schema(f"{what} must be msgpack bin (raw little-endian bytes), got {_show(v)}")
    return v


def _names(v: object, what: str, n_max: int, over: str, name_max: int) -> tuple[str, ...]:
    if type(v) is not list or not v:
        raise _schema(f"{what} must be a non-empty list of strings, got {_show(v)}")
    if len(v) > n_max:
        raise MessageError(over, f"{what} has {len(v)} entries, the limit is {n_max}")
    for i, s in enumerate(v):
        if type(s) is not str or not s:
            raise _schema(f"{what}[{i}] must be a non-empty string")
        if len(s) > name_max:
            raise MessageError(
                "name-too-long", f"{what}[{i}] has {len(s)} characters, the limit is {name_max}"
            )
    return tuple(v)


def _show(v: object) -> str:
    if isinstance(v, bytes | str | list | dict):
        return f"{type(v).__name__} of length {len(v)}"
    return f"{type(v).__name__} {v!r}"[:80]


def _map(body: list[Any], kind: str) -> dict[str, Any]:
    if len(body) < 2 or type(body[1]) is not dict:
        raise _schema(f"{kind} body must be [version, map]")
    m: dict[str, Any] = body[1]
    return m


def _get(m: Mapping[str, Any], key: str, kind: str) -> Any:
    try:
        return m[key]
    except KeyError:
        raise _schema(f"{kind} is missing field {key!r}") from None


def _scalars(v: object, what: str, lim: Limits) -> dict[str, Scalar]:
    if type(v) is not dict:
        raise _schema(f"{what} must be a map, got {_show(v)}")
    for k, x in v.items():
        _text(k, f"{what} key", lim.max_name_bytes, empty=False, reason="name-too-long")
        if x is None or type(x) in (bool, int):
            continue
        if type(x) is float:
            continue
        if type(x) is str:
            _description(x, f"{what}[{k!r}]", lim)
            continue
        raise _schema(f"{what}[{k!r}] must be nil, bool, int, float or a short string")
    out: dict[str, Scalar] = v
    return out


def _decode_frame(subject: str, body: list[Any], lim: Limits) -> Frame:
    if len(body) != 10:
        if len(body) < 10:
            raise _schema(f"frame body has {len(body)} fields, needs 10")
        body = body[:10]  # a newer minor version's extra fields
    # Unpacked from the list itself: a slice would copy it, for every frame.
    _, sid, source, seq, tc, tp, clock, root, rot, trans = body
    # One combined test on the hot path; the field-by-field checks below only run to say
    # what is wrong.
    if not (
        type(sid) is str
        and len(sid) == 16
        and type(source) is int
        and source >= 0
        and type(seq) is int
        and seq >= 0
        and type(tc) is int
        and _I64_MIN <= tc <= _I64_MAX
        and type(tp) is int
        and _I64_MIN <= tp <= _I64_MAX
        and (clock == "realtime" or clock == "monotonic")
        and type(root) is bytes
        and len(root) == 12
        and type(rot) is bytes
    ):
        _hex_id(sid, "frame skeleton id")
        _uint64(source, "frame source")
        _uint64(seq, "frame seq")
        _int64(tc, "frame capture time")
        _int64(tp, "frame publish time")
        _clock(clock)
        raise _schema("frame root must be bin of 12 bytes and rotations bin")
    nbytes = len(rot)
    n = nbytes >> 4
    if nbytes & 15 or not 0 < n <= lim.max_joints:
        if n > lim.max_joints and not nbytes & 15:
            raise MessageError(
                "too-many-joints", f"frame has {n} rotations, the limit is {lim.max_joints}"
            )
        raise MessageError(
            "length", f"frame rotations are {nbytes} bytes: need 16 x J bytes, J >= 1"
        )
    if trans is not None and (type(trans) is not bytes or len(trans) != 12 * n):
        raise MessageError(
            "length",
            f"frame translations must be {12 * n} bytes for {n} joints, got {_show(trans)}",
        )
    # The arrays become read-only views of these immutable bytes when first used.
    return Frame._wire(subject, sid, source, seq, tc, tp, clock, root, rot, trans)


def _decode_markers(subject: str, body: list[Any], lim: Limits) -> Markers:
    if len(body) < 10:
        raise _schema(f"markers body has {len(body)} fields, needs 10")
    lid, source, seq, tc, tp, clock, pos, res, cams = body[1:10]
    pos = _bin(pos, "markers positions")
    n = len(pos) // 12
    if len(pos) % 12 or not 0 < n <= lim.max_markers:
        if n > lim.max_markers and not len(pos) % 12:
            raise MessageError(
                "too-many-markers", f"markers has {n} positions, the limit is {lim.max_markers}"
            )
        raise MessageError(
            "length", f"markers positions are {len(pos)} bytes: need 12 x P bytes, P >= 1"
        )
    residuals = cameras = None
    if res is not None:
        if type(res) is not bytes or len(res) != 4 * n:
            raise MessageError(
                "length", f"markers residuals must be {4 * n} bytes, got {_show(res)}"
            )
        residuals = np.frombuffer(res, dtype="<f4")
    if cams is not None:
        if type(cams) is not bytes or len(cams) != n:
            raise MessageError("length", f"markers cameras must be {n} bytes, got {_show(cams)}")
        cameras = np.frombuffer(cams, dtype=np.uint8)
    return Markers(
        subject,
        _hex_id(lid, "markers label set id"),
        _uint64(source, "markers source"),
        _uint64(seq, "markers seq"),
        _int64(tc, "markers capture time"),
        _int64(tp, "markers publish time"),
        _clock(clock),
        np.frombuffer(pos, dtype="<f4").reshape(n, 3),
        residuals,
        cameras,
    )


def _decode_skeleton(subject: str, body: list[Any], lim: Limits) -> SkeletonMessage:
    m = _map(body, "skeleton")
    k = "skeleton"
    names = _names(
        _get(m, "names", k), "skeleton names", lim.max_joints, "too-many-joints",
        lim.max_name_bytes,
    )  # fmt: skip
    n = len(names)
    parents = _bin(_get(m, "parents", k), "skeleton parents")
    offsets = _bin(_get(m, "offsets", k), "skeleton offsets")
    rest = _bin(_get(m, "rest", k), "skeleton rest rotations")
    end_site = _bin(_get(m, "end_site", k), "skeleton end_site")
    for what, buf, size in (
        ("parents", parents, 4 * n),
        ("offsets", offsets, 24 * n),
        ("rest rotations", rest, 32 * n),
        ("end_site", end_site, n),
    ):
        if len(buf) != size:
            raise MessageError(
                "length", f"skeleton {what} must be {size} bytes for {n} nodes, got {len(buf)}"
            )
    channels = _get(m, "channels", k)
    if type(channels) is not list or len(channels) != n:
        raise MessageError("length", f"skeleton channels must be a list of {n} lists")
    for j, ch in enumerate(channels):
        if (
            type(ch) is not list
            or len(ch) > 6
            # Types first: set() of a nested list would raise TypeError, not a MessageError.
            or not (all(type(c) is str and c in _CHANNELS for c in ch))
            or len(set(ch)) != len(ch)
        ):
            raise _schema(f"skeleton channels[{j}] must be up to 6 distinct BVH channel names")
    units = _get(m, "units", k)
    if units not in UNITS:
        raise _schema(f"skeleton units must be one of {UNITS}, got {_show(units)}")
    up = _get(m, "up", k)
    if up not in UP_AXES:
        raise _schema(f"skeleton up axis must be one of {UP_AXES}, got {_show(up)}")
    off = np.frombuffer(offsets, dtype="<f8").reshape(n, 3)
    rr = np.frombuffer(rest, dtype="<f8").reshape(n, 4)
    if not (np.isfinite(off).all() and np.isfinite(rr).all()):
        raise _schema("skeleton offsets and rest rotations must be finite")
    flags = np.frombuffer(end_site, dtype=np.uint8)
    if (flags > 1).any():
        raise _schema("skeleton end_site bytes must be 0 or 1")
    try:
        skeleton = Skeleton(
            names=names,
            parents=np.frombuffer(parents, dtype="<i4").astype(np.int64),
            offsets=off,
            end_site=flags.astype(bool),
            channels=tuple(tuple(c) for c in channels),
            units=str(units),
            rest_rotations=rr,
        )
    except LivemocapError as exc:
        raise _schema(f"not a valid skeleton: {exc}") from None
    sid = _hex_id(_get(m, "id", k), "skeleton id")
    actual = skeleton.content_id()
    if actual != sid:
        raise MessageError(
            "skeleton-id", f"skeleton id {sid} does not match its content ({actual})"
        )
    return SkeletonMessage(
        subject,
        skeleton,
        sid,
        up_axis=str(up),
        rate=_number(_get(m, "rate", k), "skeleton rate"),
        description=_description(_get(m, "description", k), "skeleton description", lim),
        source=_uint64(_get(m, "source", k), "skeleton source"),
        publish_ns=_int64(_get(m, "t_publish", k), "skeleton publish time"),
        clock=_clock(_get(m, "clock", k)),
    )


def _decode_markerset(subject: str, body: list[Any], lim: Limits) -> MarkerSet:
    m = _map(body, "markerset")
    k = "markerset"
    labels = _names(
        _get(m, "labels", k), "markerset labels", lim.max_markers, "too-many-markers",
        lim.max_name_bytes,
    )  # fmt: skip
    units = _get(m, "units", k)
    if units not in UNITS:
        raise _schema(f"markerset units must be one of {UNITS}, got {_show(units)}")
    lid = _hex_id(_get(m, "id", k), "markerset id")
    actual = label_set_id(labels, str(units))
    if actual != lid:
        raise MessageError(
            "markerset-id", f"label set id {lid} does not match its labels ({actual})"
        )
    return MarkerSet(
        subject,
        labels,
        lid,
        units=str(units),
        rate=_number(_get(m, "rate", k), "markerset rate"),
        description=_description(_get(m, "description", k), "markerset description", lim),
        source=_uint64(_get(m, "source", k), "markerset source"),
        publish_ns=_int64(_get(m, "t_publish", k), "markerset publish time"),
        clock=_clock(_get(m, "clock", k)),
    )


def _decode_hello(subject: str, body: list[Any], lim: Limits) -> Hello:
    m = _map(body, "hello")
    k = "hello"
    subjects = _get(m, "subjects", k)
    if type(subjects) is not list or len(subjects) > MAX_LIST_LEN:
        raise _schema(f"hello subjects must be a list of up to {MAX_LIST_LEN} names")
    # The receiver's own limits, as for the subjects it tracks and the topics it parses.
    if len(subjects) > lim.max_subjects:
        raise MessageError(
            "too-many-subjects",
            f"hello lists {len(subjects)} subjects, the limit is {lim.max_subjects}",
        )
    for s in subjects:
        try:
            check_subject(s)
        except MessageError:
            raise _schema(f"hello subjects contains an invalid subject {_show(s)}") from None
        if len(s.encode("utf-8")) > lim.max_subject_bytes:
            raise MessageError(
                "subject-too-long",
                f"hello lists a subject of {len(s.encode('utf-8'))} bytes, the limit is "
                f"{lim.max_subject_bytes}",
            )
    pid = _get(m, "pid", k)
    if type(pid) is not int or pid < 0:
        raise _schema(f"hello pid must be a non-negative integer, got {_show(pid)}")
    return Hello(
        subject,
        role=_name(_get(m, "role", k), "hello role", lim),
        protocol=_name(_get(m, "protocol", k), "hello protocol", lim),
        software=_name(_get(m, "software", k), "hello software", lim),
        host=_name(_get(m, "host", k), "hello host", lim),
        pid=pid,
        started_ns=_int64(_get(m, "t_start", k), "hello start time"),
        subjects=tuple(subjects),
        interval=_number(_get(m, "interval", k), "hello interval"),
        source=_uint64(_get(m, "source", k), "hello source"),
        publish_ns=_int64(_get(m, "t_publish", k), "hello publish time"),
        clock=_clock(_get(m, "clock", k)),
    )


def _count(v: object, what: str) -> int:
    if type(v) is not int or v < 0:
        raise _schema(f"{what} must be a non-negative integer, got {_show(v)}")
    return v


def _decode_stats(subject: str, body: list[Any], lim: Limits) -> Stats:
    m = _map(body, "stats")
    k = "stats"
    rejected = _get(m, "rejected", k)
    if type(rejected) is not dict:
        raise _schema("stats rejected must be a map of reason to count")
    for reason, n in rejected.items():
        _text(reason, "stats rejected reason", MAX_NAME_BYTES)
        _count(n, f"stats rejected[{reason!r}]")
    topics_raw = _get(m, "topics", k)
    if type(topics_raw) is not list:
        raise _schema("stats topics must be a list")
    topics = []
    for t in topics_raw:
        if type(t) is not dict:
            raise _schema("stats topics entries must be maps")
        topics.append(
            TopicStats(
                kind=_text(_get(t, "kind", k), "stats topic kind", _MAX_KIND_BYTES),
                subject=_text(_get(t, "subject", k), "stats topic subject", MAX_SUBJECT_BYTES),
                messages=_count(_get(t, "messages", k), "stats topic messages"),
                bytes=_count(_get(t, "bytes", k), "stats topic bytes"),
                rate_hz=_number(_get(t, "rate", k), "stats topic rate"),
                age_s=_number(_get(t, "age", k), "stats topic age"),
                latency_p50_us=_number(_get(t, "p50_us", k), "stats topic p50"),
                latency_p99_us=_number(_get(t, "p99_us", k), "stats topic p99"),
            )
        )
    pid = _get(m, "pid", k)
    return Stats(
        subject,
        protocol=_text(_get(m, "protocol", k), "stats protocol", MAX_NAME_BYTES),
        software=_text(_get(m, "software", k), "stats software", MAX_NAME_BYTES),
        host=_text(_get(m, "host", k), "stats host", MAX_NAME_BYTES),
        pid=_count(pid, "stats pid"),
        uptime_s=_number(_get(m, "uptime", k), "stats uptime"),
        producers=_count(_get(m, "producers", k), "stats producers"),
        consumers=_count(_get(m, "consumers", k), "stats consumers"),
        received=_count(_get(m, "received", k), "stats received"),
        forwarded=_count(_get(m, "forwarded", k), "stats forwarded"),
        received_bytes=_count(_get(m, "received_bytes", k), "stats received_bytes"),
        forwarded_bytes=_count(_get(m, "forwarded_bytes", k), "stats forwarded_bytes"),
        rejected=dict(rejected),
        auth_failures=_count(_get(m, "auth_failures", k), "stats auth_failures"),
        topics=topics,
        source=_uint64(_get(m, "source", k), "stats source"),
        publish_ns=_int64(_get(m, "t_publish", k), "stats publish time"),
        clock=_clock(_get(m, "clock", k)),
    )


def _decode_control(subject: str, body: list[Any], lim: Limits) -> ControlRequest:
    m = _map(body, "control")
    op = _text(_get(m, "op", "control"), "control op", 64, empty=False)
    return ControlRequest(subject, op, _scalars(_get(m, "args", "control"), "control args", lim))


def _decode_reply(subject: str, body: list[Any], lim: Limits) -> ControlReply:
    m = _map(body, "reply")
    ok = _get(m, "ok", "reply")
    if type(ok) is not bool:
        raise _schema(f"reply ok must be a bool, got {_show(ok)}")
    return ControlReply(
        subject,
        ok,
        _description(_get(m, "error", "reply"), "reply error", lim),
        _scalars(_get(m, "result", "reply"), "reply result", lim),
    )


_DECODERS: dict[str, Any] = {
    "frame": _decode_frame,
    "markers": _decode_markers,
    "skeleton": _decode_skeleton,
    "markerset": _decode_markerset,
    "hello": _decode_hello,
    "stats": _decode_stats,
    "control": _decode_control,
    "reply": _decode_reply,
}


def decode(
    message: bytes, *, max_bytes: int | None = None, limits: Limits = DEFAULT_LIMITS
) -> Message:
    """Decode and validate one message (the bytes of one ZeroMQ frame).

    Args:
        message: the received bytes.
        max_bytes: size cap in bytes (default ``limits.max_message_bytes``); larger messages
            are refused before parsing.
        limits: the receiver's resource limits (:class:`Limits`); each violation raises with
            its own reason.

    Returns:
        The message object; numpy arrays in it are read-only views of the received bytes.

    Raises:
        MessageError: with ``reason`` telling what was wrong (see :class:`MessageError`).
    """
    cap = limits.max_message_bytes if max_bytes is None else max_bytes
    size = len(message)
    if size > cap:
        raise MessageError("size", f"message of {size} bytes exceeds {cap} bytes")
    # One split finds the topic's parts and (for a message of usual size) copies out the body,
    # cheaper than two bounded finds, a topic slice and a memoryview. Only topics that passed
    # split_topic and these limits are in the cache, so a hit is as good as that check.
    parts = (message if size <= _SPLIT_BYTES else message[:_SPLIT_BYTES]).split(b"/", 3)
    topics = limits._topics
    known = topics.get((parts[1], parts[2])) if len(parts) == 4 and parts[0] == b"lm" else None
    if known is None:
        kind, subject, offset = split_topic(message)
        kind_end = 3 + len(kind)
        n = offset - kind_end - 2  # the subject's bytes
        if n > limits.max_subject_bytes:
            raise MessageError(
                "subject-too-long", f"subject of {n} bytes, the limit is {limits.max_subject_bytes}"
            )
        if len(topics) >= _CACHE_LIMIT:
            topics.clear()
        topics[(message[3:kind_end], message[kind_end + 1 : offset - 1])] = (kind, subject)
        packed: bytes | memoryview = (
            message[offset:] if size <= _SPLIT_BYTES else memoryview(message)[offset:]
        )
    else:
        kind, subject = known
        if size <= _SPLIT_BYTES:
            packed = parts[3]
        else:
            packed = memoryview(message)[len(parts[1]) + len(parts[2]) + 5 :]
    try:
        # raw=False, use_list=True, strict_map_key=True and timestamp=0 are msgpack 1.x's own
        # defaults (pyproject requires >= 1.0), and a bin is bounded by the buffer, which is at
        # most ``cap`` bytes: only the limits that differ are passed (each keyword costs time).
        body = msgpack.unpackb(
            packed,
            max_str_len=MAX_TEXT_BYTES,
            max_array_len=MAX_LIST_LEN,
            max_map_len=MAX_MAP_LEN,
            max_ext_len=0,
        )
    except _UNPACK_ERRORS as exc:
        if "max_str_len" in str(exc):
            raise MessageError(
                "text-too-long", f"{kind} holds a string over {MAX_TEXT_BYTES} bytes ({exc})"
            ) from None
        raise MessageError(
            "msgpack", f"{kind} body is not one valid msgpack value ({exc})"
        ) from None
    if type(body) is not list or not body or type(body[0]) is not int or body[0] != PROTOCOL_MAJOR:
        _check_envelope(kind, body)
    try:
        if kind == "frame":
            return _decode_frame(subject, body, limits)
        msg: Message = _DECODERS[kind](subject, body, limits)
    except (TypeError, ValueError, KeyError, IndexError, AttributeError, OverflowError) as exc:
        # A safety net: the checks above are meant to catch everything, but hostile input must
        # never escape as anything but a MessageError (a receiver would die of it).
        raise MessageError(
            "schema", f"{kind} body is malformed ({type(exc).__name__}: {exc})"
        ) from None
    return msg


def _check_envelope(kind: str, body: object) -> None:
    if type(body) is not list or not body:
        raise _schema(f"{kind} body must be a msgpack array starting with the version")
    version = body[0]
    if type(version) is not int:
        raise _schema(
            f"{kind} body must start with the protocol major version, got {_show(version)}"
        )
    if version != PROTOCOL_MAJOR:
        raise MessageError(
            "version",
            f"{kind} has protocol major version {version}; this receiver speaks {PROTOCOL_MAJOR}",
        )


def check_frame(frame: Frame, skeleton: SkeletonMessage) -> None:
    """Check a frame's arrays against the skeleton it names (same id, J nodes).

    Raises:
        MessageError: ``unknown-skeleton`` if the ids differ, ``length`` if J differs.
    """
    if frame.skeleton_id != skeleton.skeleton_id:
        raise MessageError(
            "unknown-skeleton",
            f"frame of {frame.subject!r} names skeleton {frame.skeleton_id}, "
            f"not {skeleton.skeleton_id}",
        )
    n = skeleton.skeleton.n_joints
    if frame.n_joints != n:
        raise MessageError(
            "length",
            f"frame of {frame.subject!r} has {frame.n_joints} rotations, "
            f"skeleton {skeleton.skeleton_id} has {n} nodes",
        )


def check_markers(markers: Markers, markerset: MarkerSet) -> None:
    """Check a markers message's arrays against its marker set (same id, P labels).

    Raises:
        MessageError: ``unknown-markerset`` if the ids differ, ``length`` if P differs.
    """
    if markers.label_set_id != markerset.label_set_id:
        raise MessageError(
            "unknown-markerset",
            f"markers of {markers.subject!r} name label set {markers.label_set_id}, "
            f"not {markerset.label_set_id}",
        )
    n = len(markerset.labels)
    if markers.positions.shape[0] != n:
        raise MessageError(
            "length",
            f"markers of {markers.subject!r} have {markers.positions.shape[0]} positions, "
            f"label set {markerset.label_set_id} has {n} labels",
        )
