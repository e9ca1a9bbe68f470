"""Machinery every live-capture receiver shares: sockets, drop counting, bus publishing, staleness.

A receiver (NatNet, MVN, Axis, Rokoko, VMC) owns one or more sockets and a protocol decoder. This
module gives it:

* :class:`DatagramError`, raised by decoders with a short ``reason`` code; :class:`Receiver`
  catches it, counts the datagram as dropped under that reason and goes on. Nothing a sender
  transmits can stop a receiver.
* :func:`open_udp` (loopback by default, optional multicast) and :class:`TcpStream` (a client
  that reconnects with back-off).
* :class:`BusSink`, which publishes decoded skeletons, poses and markers on the bus, republishes
  a skeleton only when its content changes (so a changed definition replaces the old one), and
  marks subjects stale when their source goes quiet.
* :func:`local_from_world` and :func:`mirror_z`: turning sources that send world-space segment
  orientations, or left-handed coordinates, into the bus convention (local rotations, right-handed,
  Y up, metres). Changes of up axis and unit use :mod:`livemocap.transforms.axes`.
"""

from __future__ import annotations

import errno
import logging
import math
import select
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from livemocap.errors import SourceError
from livemocap.model import Skeleton
from livemocap.transforms import quat

if TYPE_CHECKING:
    from livemocap.bus.publisher import Publisher

__all__ = [
    "MIRROR_Z_POSITION",
    "MIRROR_Z_ROTATION",
    "AxesMap",
    "BusSink",
    "DatagramError",
    "Receiver",
    "ReceiverStats",
    "TcpStream",
    "WorldToLocal",
    "local_from_world",
    "mirror_z",
    "open_udp",
    "subject_name",
]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Largest UDP payload accepted (the IPv4 maximum); bigger reads are counted as "oversized".
MAX_DATAGRAM = 65507
#: Socket receive buffer asked for: a few hundred ms of the fastest stream, so a short hiccup in
#: the receiving process drops nothing.
RCVBUF_BYTES = 4 << 20


class DatagramError(SourceError):
    """A datagram (or stream record) broke its protocol; ``reason`` is the counter it goes to.

    Reasons used by the receivers: ``truncated`` (shorter than its own layout says),
    ``oversized`` (longer than the protocol allows or than its own length fields say),
    ``version`` (a protocol version this receiver does not speak), ``magic`` (not this protocol
    at all), ``malformed`` (inconsistent content: counts, NaN, bad UTF-8, unknown ids),
    ``unsupported`` (valid but a kind this receiver does not decode), ``incomplete`` (a
    multi-part sample missing parts).

    Args:
        reason: the counter name.
        detail: what was wrong and what was expected.
        offset: byte offset in the datagram where it went wrong, when known.
    """

    def __init__(self, reason: str, detail: str, offset: int | None = None) -> None:
        self.reason = reason
        self.detail = detail
        self.offset = offset
        where = "" if offset is None else f" (byte {offset})"
        super().__init__(f"{reason}: {detail}{where}")


@dataclass(slots=True)
class ReceiverStats:
    """Counters of one receiver.

    Attributes:
        datagrams: datagrams (or stream records) read.
        bytes: bytes read.
        frames: poses published.
        marker_frames: marker frames published.
        skeletons: skeleton definitions published (first ones and changes).
        dropped: datagrams dropped, by reason (see :class:`DatagramError`).
        stale_events: times a subject went stale.
        resumes: times a stale subject came back.
        connects: stream connections made (TCP sources).
        disconnects: stream connections lost.
    """

    datagrams: int = 0
    bytes: int = 0
    frames: int = 0
    marker_frames: int = 0
    skeletons: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    stale_events: int = 0
    resumes: int = 0
    connects: int = 0
    disconnects: int = 0

    @property
    def dropped_total(self) -> int:
        """All dropped datagrams."""
        return sum(self.dropped.values())

    def drop(self, reason: str) -> None:
        """Count one dropped datagram under ``reason``."""
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def as_dict(self) -> dict[str, object]:
        """The counters as a plain dict (for logs and JSON)."""
        return {
            "datagrams": self.datagrams,
            "bytes": self.bytes,
            "frames": self.frames,
            "marker_frames": self.marker_frames,
            "skeletons": self.skeletons,
            "dropped": dict(self.dropped),
            "stale_events": self.stale_events,
            "resumes": self.resumes,
            "connects": self.connects,
            "disconnects": self.disconnects,
        }


def subject_name(raw: str, fallback: str) -> str:
    """A valid bus subject from a name a source sent (printable, no '/', at most 64 bytes).

    Args:
        raw: the source's name for the actor, skeleton or rigid body.
        fallback: used when nothing printable is left.
    """
    cleaned = "".join(c if c.isprintable() and c != "/" else "_" for c in raw).strip()
    out = cleaned.encode("utf-8")[:64].decode("utf-8", "ignore").strip()
    return out or fallback


# ------------------------------------------------------------------------------------------
# Coordinate conventions


def mirror_z(rotations: ArrayLike, positions: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Left-handed Y-up (Unity: x right, y up, z forward) to right-handed Y-up, z backward.

    A change of handedness is a reflection, which no rotation (and so no
    :func:`livemocap.transforms.axes.change_basis`) can express: positions get ``z -> -z`` and
    rotations ``(w, x, y, z) -> (w, -x, -y, z)`` (the rotation axis is a pseudovector).

    Args:
        rotations: (..., 4) w, x, y, z quaternions.
        positions: (..., 3) positions.

    Returns:
        ((..., 4) rotations, (..., 3) positions) as float64 copies, same units.
    """
    q = np.array(rotations, dtype=np.float64, copy=True)
    p = np.array(positions, dtype=np.float64, copy=True)
    q[..., 1:3] *= -1.0
    p[..., 2] *= -1.0
    return q, p


#: :func:`mirror_z` as (4, 4) and (3, 3) matrices on row vectors (``q @ M``, ``p @ M``), for
#: folding it into :class:`WorldToLocal`.
MIRROR_Z_ROTATION = np.diag([1.0, -1.0, -1.0, 1.0])
MIRROR_Z_POSITION = np.diag([1.0, 1.0, -1.0])


def _bilinear_tensors() -> tuple[FloatArray, FloatArray]:
    """Constant tensors that turn quaternion math into one matrix product per frame.

    ``_CONJ_PRODUCT`` (16, 4): ``outer(a, b).reshape(16) @ _CONJ_PRODUCT == conj(a) * b``.
    ``_ROTATION`` (16, 9): ``outer(q, q).reshape(16) @ _ROTATION == to_matrix(q).reshape(9)``
    (for unit q). Both are read off :mod:`livemocap.transforms.quat`, so they follow its
    conventions by construction.
    """
    eye = np.eye(4)
    conj = np.empty((4, 4, 4))
    for j in range(4):
        for k in range(4):
            conj[j, k] = quat.multiply(quat.conjugate(eye[j]), eye[k])

    def form(q: FloatArray) -> FloatArray:
        # to_matrix is I + a quadratic form; for unit q, I = |q|^2 I: homogeneous quadratic.
        out: FloatArray = (quat.to_matrix(q) - np.eye(3) + np.dot(q, q) * np.eye(3)).reshape(9)
        return out

    rot = np.empty((4, 4, 9))
    for j in range(4):
        for k in range(4):
            # Polarisation: the symmetric bilinear coefficients of the quadratic form.
            rot[j, k] = 0.5 * (form(eye[j] + eye[k]) - form(eye[j]) - form(eye[k]))
        rot[j, j] = form(eye[j])
    return conj.reshape(16, 4), rot.reshape(16, 9)


_CONJ_PRODUCT, _ROTATION = _bilinear_tensors()
_add_reduce = np.add.reduce


class WorldToLocal:
    """World segment poses to local joint poses for one skeleton (see :func:`local_from_world`).

    Everything that depends only on the tree is precomputed here, so a pose costs a handful of
    array operations whatever J is: one gather of every product of parent and child values the
    formulas need (``conj(q_parent) * q`` is bilinear, ``R(q_parent)^T (x - x_parent)`` is cubic
    in the inputs) and one matrix product with constant weights. A root has a virtual parent,
    an identity pose at the origin (the buffer's last row), so it needs no special case.

    Linear maps of the result (a change of axes and units, a mirror) commute with world to
    local (``C (conj(p) q) C^-1 = conj(C p C^-1) (C q C^-1)``), so they are folded into the
    weights and cost nothing per pose.

    Args:
        parents: (J,) parent index per joint, -1 for roots.
        rotation_map: optional (4, 4) matrix applied to every local rotation as a row vector
            (w, x, y, z) @ M, e.g. :attr:`AxesMap.rotation_matrix`.
        position_map: optional (3, 3) matrix applied to every local translation as a row
            vector, e.g. :attr:`AxesMap.position_matrix` (units included).

    Attributes:
        buffer: (J + 1, 8) float64 input rows ``[free, x, y, z, qw, qx, qy, qz]`` for
            :meth:`pose`; column 0 is not read (a decoder may copy an id there), the last row is
            the virtual parent and must not be written.
    """

    #: Columns of :attr:`buffer`.
    POSITION = slice(1, 4)
    ROTATION = slice(4, 8)

    def __init__(
        self,
        parents: ArrayLike,
        *,
        rotation_map: ArrayLike | None = None,
        position_map: ArrayLike | None = None,
    ) -> None:
        par = np.asarray(parents, dtype=np.int64).reshape(-1)
        n = len(par)
        if n and (par.max() >= n or par.min() < -1):
            raise ValueError(f"parents must be -1 or in 0..{n - 1}")
        self.n_joints = n
        rmap = np.eye(4) if rotation_map is None else np.asarray(rotation_map, np.float64)
        pmap = np.eye(3) if position_map is None else np.asarray(position_map, np.float64)
        cols = 11  # buffer columns 8:11 hold x - x_parent, filled by pose()
        self._cols = cols
        self._pi = np.where(par < 0, n, par)
        # Per product term k (a column of the gathered (3, J, K) array): three buffer cells.
        # Bilinear terms q_parent[a] * q[b] take the constant 1 (the virtual row's w) third.
        rot3 = (_ROTATION.reshape(16, 3, 3) @ pmap).reshape(4, 4, 3, 3)
        par_col, own_col, third, weights = [], [], [], []
        for a in range(4):
            for b in range(4):
                par_col.append(4 + a)
                own_col.append(("own", 4 + b))
                third.append(("one", 0))
                weights.append(np.concatenate([_CONJ_PRODUCT[4 * a + b] @ rmap, np.zeros(3)]))
        for a in range(4):
            for b in range(a, 4):
                # q_parent[a] q_parent[b] is symmetric: one term for both orders.
                coef = rot3[a, b] + (rot3[b, a] if a != b else 0.0)
                for i in range(3):
                    par_col.append(4 + a)
                    own_col.append(("par", 4 + b))
                    third.append(("own", 8 + i))
                    weights.append(np.concatenate([np.zeros(4), coef[i]]))
        self._weights = np.array(weights)
        own_row = np.arange(n) * cols
        par_row = self._pi * cols
        one = n * cols + 4  # the virtual row's w: always 1.0

        def cells(spec: list[tuple[str, int]]) -> NDArray[np.intp]:
            out = np.empty((n, len(spec)), np.intp)
            for k, (who, c) in enumerate(spec):
                out[:, k] = one if who == "one" else (own_row if who == "own" else par_row) + c
            return out

        self._cells = np.stack([cells([("par", c) for c in par_col]), cells(own_col), cells(third)])
        self._buf = np.zeros((n + 1, cols))
        self._buf[n, 4] = 1.0
        self._flat = self._buf.reshape(-1)
        self.buffer = self._buf[:, :8]
        self._x = self._buf[:n, 1:4]
        self._d = self._buf[:n, 8:11]
        self._px = self._buf[:, 1:4]

    def pose(self) -> FloatArray:
        """(J, 7) local poses ``[w, x, y, z, tx, ty, tz]`` (maps applied) of :attr:`buffer`."""
        np.subtract(self._x, self._px.take(self._pi, 0), out=self._d)
        t = self._flat.take(self._cells)
        out: FloatArray = (t[0] * t[1] * t[2]) @ self._weights
        return out

    def __call__(
        self, world_rotations: ArrayLike, world_positions: ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """((J, 4) local rotations, (J, 3) local translations) of one world pose.

        Args:
            world_rotations: (J, 4) w, x, y, z unit quaternions.
            world_positions: (J, 3) positions, any unit.
        """
        n = self.n_joints
        buf = self._buf
        buf[:n, 4:8] = world_rotations
        buf[:n, 1:4] = world_positions
        out = self.pose()
        return out[:, :4], out[:, 4:]


def local_from_world(
    parents: ArrayLike, world_rotations: ArrayLike, world_positions: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Local rotations and translations from world-space segment orientations and positions.

    The inverse of forward kinematics (docs/conventions.md): for a joint ``j`` with parent ``p``,
    ``local_rot[j] = world_rot[p]^-1 * world_rot[j]`` and ``local_trans[j] =
    rotate(world_rot[p]^-1, world_pos[j] - world_pos[p])``; a root keeps its world values. So FK of
    the result reproduces ``world_positions`` exactly (up to rounding).

    Args:
        parents: (J,) parent index per joint, -1 for roots.
        world_rotations: (J, 4) w, x, y, z unit quaternions.
        world_positions: (J, 3) positions, any unit.

    Returns:
        ((J, 4) local rotations, (J, 3) local translations in the same unit), float64.
    """
    return WorldToLocal(parents)(world_rotations, world_positions)


class AxesMap:
    """A change of axes and units, precomputed for the per-datagram path.

    The same map as :func:`livemocap.transforms.axes.change_basis` with ``basis`` and
    ``scale`` (``q -> C q C^-1``, ``p -> s C p``), applied as one 3x3 matrix product.

    Args:
        basis: (4,) rotation C from the source's axes to the bus's (e.g.
            ``basis_rotation("z", "y")``).
        scale: bus units per source unit (e.g. ``unit_scale("cm", "m")``).
    """

    def __init__(self, basis: ArrayLike, scale: float = 1.0) -> None:
        self.basis = np.asarray(basis, dtype=np.float64)
        self.scale = float(scale)
        self._m = quat.to_matrix(self.basis).T.copy()  # row vectors: v @ R^T
        #: (4, 4): the map on (w, x, y, z) rows, ``q @ rotation_matrix``.
        self.rotation_matrix = np.eye(4)
        self.rotation_matrix[1:, 1:] = self._m
        #: (3, 3): the map on position rows, units included, ``p @ position_matrix``.
        self.position_matrix = self._m * self.scale

    def __call__(self, rotations: ArrayLike, positions: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """((..., 4) rotations, (..., 3) positions) in the new axes and units."""
        q = np.asarray(rotations, dtype=np.float64)
        out = np.empty(q.shape)
        out[..., 0] = q[..., 0]
        out[..., 1:] = q[..., 1:] @ self._m
        pos = (np.asarray(positions, dtype=np.float64) @ self._m) * self.scale
        return out, pos


# ------------------------------------------------------------------------------------------
# Sockets


def open_udp(
    host: str = "127.0.0.1",
    port: int = 0,
    *,
    multicast_group: str | None = None,
    interface: str = "127.0.0.1",
    rcvbuf: int = RCVBUF_BYTES,
) -> socket.socket:
    """A non-blocking UDP socket bound to ``host:port`` (loopback by default).

    Args:
        host: address to bind; "127.0.0.1" keeps the receiver unreachable from other machines.
            With ``multicast_group`` the socket binds the group address instead.
        port: UDP port (0: any free port, see ``getsockname()``).
        multicast_group: join this IPv4 multicast group (e.g. NatNet's 239.255.42.99).
        interface: local interface address to join the group on.
        rcvbuf: receive buffer size in bytes to ask for.

    Raises:
        SourceError: the address cannot be bound or the group joined.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        if multicast_group is not None:
            # Several listeners of one group on one host must be able to share the port.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((multicast_group, port))
            mreq = socket.inet_aton(multicast_group) + socket.inet_aton(interface)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        else:
            sock.bind((host, port))
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        where = f"{multicast_group or host}:{port}"
        raise SourceError(f"cannot open UDP socket on {where}: {exc.strerror or exc}") from None
    return sock


class TcpStream:
    """A TCP client that connects, and reconnects with back-off, to a streaming server.

    Args:
        host, port: the server.
        retry_s: first delay before reconnecting; doubles up to ``max_retry_s``.
        max_retry_s: longest delay between attempts.
    """

    def __init__(
        self, host: str, port: int, *, retry_s: float = 0.1, max_retry_s: float = 2.0
    ) -> None:
        self.host = host
        self.port = port
        self.retry_s = retry_s
        self.max_retry_s = max_retry_s
        self.sock: socket.socket | None = None
        self._delay = retry_s
        self._next_attempt = 0.0
        self._connecting = False

    @property
    def connected(self) -> bool:
        """True while a connection is established."""
        return self.sock is not None and not self._connecting

    def maintain(self, now: float) -> bool:
        """Start or finish connecting when due; returns True when a connection just came up."""
        if self.sock is not None and self._connecting:
            err = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if err == 0:
                try:
                    self.sock.getpeername()
                except OSError:
                    return False  # still in progress
                self._connecting = False
                self._delay = self.retry_s
                return True
            self._fail(now)
            return False
        if self.sock is None and now >= self._next_attempt:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setblocking(False)
            rc = s.connect_ex((self.host, self.port))
            if rc in (0, errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY):
                self.sock = s
                self._connecting = True
                return self.maintain(now)
            s.close()
            self._schedule(now)
        return False

    def recv(self, limit: int = 1 << 16) -> bytes | None:
        """Bytes available now (b"" when none); None when the connection was lost."""
        if self.sock is None or self._connecting:
            return b""
        try:
            data = self.sock.recv(limit)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            self._fail(time.monotonic())
            return None
        if not data:
            self._fail(time.monotonic())
            return None
        return data

    def _fail(self, now: float) -> None:
        if self.sock is not None:
            self.sock.close()
        self.sock = None
        self._connecting = False
        self._schedule(now)

    def _schedule(self, now: float) -> None:
        self._next_attempt = now + self._delay
        self._delay = min(self._delay * 2.0, self.max_retry_s)

    def close(self) -> None:
        """Close the connection, if any."""
        if self.sock is not None:
            self.sock.close()
        self.sock = None
        self._connecting = False


# ------------------------------------------------------------------------------------------
# Publishing


@dataclass(slots=True)
class _Subject:
    skeleton_id: str = ""
    skeleton: Skeleton | None = None
    n_joints: int = 0
    label_set_id: str = ""
    labels: tuple[str, ...] = ()
    last_ns: int = 0
    stale: bool = False


class BusSink:
    """Publishes decoded capture data on the bus and watches each subject for staleness.

    Skeletons are published once per content: calling :meth:`skeleton` again with an equal
    skeleton costs nothing, with a changed one publishes it, and the bus then replaces the old
    definition for that subject. Every pose uses the current skeleton of its subject.

    Args:
        publisher: the bus publisher (owned by the caller; used from one thread only).
        stale_after: seconds without data after which a subject is marked stale.
        stats: counters to update (a fresh :class:`ReceiverStats` by default).
        source: what the data comes from, for logs ("natnet 127.0.0.1:1510", ...).
    """

    def __init__(
        self,
        publisher: Publisher,
        *,
        stale_after: float = 1.0,
        stats: ReceiverStats | None = None,
        source: str = "",
    ) -> None:
        self.publisher = publisher
        self.stale_after = float(stale_after)
        self.stats = stats or ReceiverStats()
        self.source = source
        self._subjects: dict[str, _Subject] = {}

    # ---- queries

    def subjects(self) -> list[str]:
        """Subjects seen so far, in order of first appearance."""
        return list(self._subjects)

    def is_stale(self, subject: str) -> bool:
        """Whether ``subject`` is stale now (False for unknown subjects)."""
        st = self._subjects.get(subject)
        return bool(st and st.stale)

    def skeleton_id(self, subject: str) -> str:
        """Id of the current skeleton of ``subject`` ("" if none)."""
        st = self._subjects.get(subject)
        return "" if st is None else st.skeleton_id

    def has_skeleton(self, subject: str) -> bool:
        """Whether a skeleton was published for ``subject``."""
        return bool(self.skeleton_id(subject))

    # ---- publishing

    def skeleton(
        self, subject: str, skeleton: Skeleton, *, rate: float = 0.0, description: str = ""
    ) -> bool:
        """Publish ``skeleton`` for ``subject`` unless it is the current one; True if published.

        Skeletons are in metres, Y up (the bus convention of every live source).
        """
        st = self._state(subject)
        if skeleton is st.skeleton:
            return False  # the common case, every frame: no hashing
        if not (np.isfinite(skeleton.offsets).all() and np.isfinite(skeleton.rest_rotations).all()):
            raise DatagramError("malformed", f"{subject!r}: skeleton has NaN or infinite offsets")
        sid = skeleton.content_id()
        if sid == st.skeleton_id:
            st.skeleton = skeleton
            return False
        replaced = bool(st.skeleton_id)
        self.publisher.publish_skeleton(
            subject, skeleton, up_axis="y", rate=rate, description=description
        )
        st.skeleton_id = sid
        st.skeleton = skeleton
        st.n_joints = skeleton.n_joints
        self.stats.skeletons += 1
        log.info(
            "%s: %s skeleton of %r (%d nodes, id %s)",
            self.source or "receiver",
            "new" if replaced else "published",
            subject,
            skeleton.n_joints,
            sid,
        )
        return True

    def frame(
        self,
        subject: str,
        rotations: ArrayLike,
        translations: ArrayLike | None = None,
        *,
        root: ArrayLike | None = None,
        capture_ns: int | None = None,
        now_ns: int | None = None,
        finite: bool = False,
    ) -> None:
        """Publish one pose of ``subject`` (whose skeleton was published).

        Args:
            rotations: (J, 4) local rotations, w, x, y, z.
            translations: optional (J, 3) local translations in metres; node 0's is the root.
            root: (3,) root translation in metres when ``translations`` is None.
            capture_ns: capture time on the publisher's clock (default: now).
            now_ns: CLOCK_MONOTONIC ns of reception, for staleness (default: now).
            finite: the caller has checked that every value is finite (the check is skipped).
        """
        st = self._subjects.get(subject)
        if st is None or not st.skeleton_id:
            raise SourceError(f"no skeleton was published for {subject!r} before its frame")
        # The publisher writes float32 whatever it is given: no conversion here.
        rot = np.asarray(rotations)
        trans = None if translations is None else np.asarray(translations)
        r = trans[0] if trans is not None else root
        n = st.n_joints
        if rot.shape != (n, 4) or (trans is not None and trans.shape != (n, 3)):
            raise DatagramError(
                "malformed",
                f"{subject!r}: pose of {rot.shape[0]} joints for a skeleton of {n}",
            )
        if not finite:
            # One reduction each: a NaN or infinity anywhere makes the sum non-finite.
            total = float(_add_reduce(rot, None))
            if trans is not None:
                total += float(_add_reduce(trans, None))
            if not math.isfinite(total):
                raise DatagramError("malformed", f"{subject!r}: pose has NaN or infinite values")
        self.publisher.publish_frame(subject, rot, r, translations=trans, capture_ns=capture_ns)
        self.stats.frames += 1
        self._seen(subject, st, now_ns)

    def frames(
        self,
        subjects: Sequence[str],
        rotations: NDArray[np.floating],
        translations: NDArray[np.floating],
        *,
        capture_ns: int | None = None,
        now_ns: int | None = None,
    ) -> None:
        """Publish one pose for each of ``subjects``, values checked finite by the caller.

        The same as :meth:`frame` with ``finite=True`` per subject (a receiver that decodes
        several subjects of one datagram at once checks them all with one reduction); all
        subjects are checked before any is published.

        Args:
            subjects: S subjects, each with a published skeleton of J nodes.
            rotations: (S, J, 4) local rotations, w, x, y, z.
            translations: (S, J, 3) local translations in metres.
        """
        n = rotations.shape[1]
        if rotations.shape[2:] != (4,) or translations.shape != (len(subjects), n, 3):
            raise DatagramError(
                "malformed", f"poses {rotations.shape} and {translations.shape} do not match"
            )
        states = []
        for subject in subjects:
            st = self._subjects.get(subject)
            if st is None or not st.skeleton_id:
                raise SourceError(f"no skeleton was published for {subject!r} before its frame")
            if st.n_joints != n:
                raise DatagramError(
                    "malformed", f"{subject!r}: pose of {n} joints for a skeleton of {st.n_joints}"
                )
            states.append(st)
        publish = self.publisher.publish_frame
        for k, subject in enumerate(subjects):
            trans = translations[k]
            publish(subject, rotations[k], trans[0], translations=trans, capture_ns=capture_ns)
        self.stats.frames += len(states)
        now = time.monotonic_ns() if now_ns is None else now_ns
        for subject, st in zip(subjects, states, strict=True):
            if st.stale:
                self._seen(subject, st, now)
            else:
                st.last_ns = now

    def markers(
        self,
        subject: str,
        labels: Sequence[str],
        positions: ArrayLike,
        residuals: ArrayLike | None = None,
        *,
        rate: float = 0.0,
        description: str = "",
        capture_ns: int | None = None,
        now_ns: int | None = None,
    ) -> None:
        """Publish one frame of labelled markers, (re)publishing the marker set when it changes.

        Args:
            labels: (P,) marker labels.
            positions: (P, 3) positions in metres, NaN where occluded.
            residuals: optional (P,) residuals in metres, -1 where invalid.
        """
        st = self._state(subject)
        labels = tuple(labels)
        if labels != st.labels:
            st.label_set_id = self.publisher.publish_markerset(
                subject, labels, units="m", rate=rate, description=description
            )
            st.labels = labels
        self.publisher.publish_markers(
            subject,
            np.asarray(positions, dtype=np.float32),
            None if residuals is None else np.asarray(residuals, dtype=np.float32),
            capture_ns=capture_ns,
        )
        self.stats.marker_frames += 1
        self._seen(subject, st, now_ns)

    def forget(self, subject: str) -> None:
        """Drop what is known of ``subject`` (its next skeleton is published afresh)."""
        self._subjects.pop(subject, None)

    # ---- staleness

    def check_stale(self, now_ns: int | None = None) -> list[str]:
        """Mark subjects without data for ``stale_after`` s as stale; returns the new ones."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        limit = int(self.stale_after * 1e9)
        out = []
        for name, st in self._subjects.items():
            if not st.stale and st.last_ns and now - st.last_ns > limit:
                st.stale = True
                self.stats.stale_events += 1
                out.append(name)
                log.warning(
                    "%s: %r is stale (no data for %.1f s)",
                    self.source or "receiver",
                    name,
                    (now - st.last_ns) / 1e9,
                )
        return out

    def _state(self, subject: str) -> _Subject:
        st = self._subjects.get(subject)
        if st is None:
            st = self._subjects[subject] = _Subject()
        return st

    def _seen(self, subject: str, st: _Subject, now_ns: int | None) -> None:
        now = time.monotonic_ns() if now_ns is None else now_ns
        if st.stale:
            st.stale = False
            self.stats.resumes += 1
            log.info(
                "%s: %r is back after %.1f s",
                self.source or "receiver",
                subject,
                (now - st.last_ns) / 1e9,
            )
        st.last_ns = now


# ------------------------------------------------------------------------------------------
# The receive loop


class Receiver:
    """Base of every receiver: a select loop over UDP sockets and TCP streams.

    Subclasses open their sockets, add them with :meth:`add_socket` / :meth:`add_stream`, and
    implement :meth:`on_datagram` (and :meth:`on_stream_data`, :meth:`on_connect`,
    :meth:`on_tick` where they need them). A :class:`DatagramError` raised by a handler is
    counted as a drop and logged (rate-limited); the loop goes on.

    Args:
        sink: where decoded data goes.
        max_datagram: datagrams longer than this are dropped as ``oversized``.
    """

    protocol = "receiver"

    def __init__(self, sink: BusSink, *, max_datagram: int = MAX_DATAGRAM) -> None:
        self.sink = sink
        self.stats = sink.stats
        self.max_datagram = int(max_datagram)
        self._sockets: list[socket.socket] = []
        self._streams: list[TcpStream] = []
        self._buf = bytearray(self.max_datagram + 1)
        self._view = memoryview(self._buf)
        self._last_log: dict[str, float] = {}
        self._closed = False

    # ---- wiring

    def add_socket(self, sock: socket.socket) -> None:
        """Read datagrams from ``sock`` (non-blocking UDP)."""
        self._sockets.append(sock)

    def add_stream(self, stream: TcpStream) -> None:
        """Read bytes from ``stream``, connecting and reconnecting it as needed."""
        self._streams.append(stream)

    # ---- hooks

    def on_datagram(
        self, sock: socket.socket, data: bytes, addr: tuple[str, int], now: int
    ) -> None:
        """Decode one datagram (received at CLOCK_MONOTONIC ``now`` ns)."""
        raise NotImplementedError

    def on_stream_data(self, stream: TcpStream, data: bytes, now: int) -> None:
        """Consume bytes read from a TCP stream."""
        raise NotImplementedError

    def on_connect(self, stream: TcpStream) -> None:
        """A stream connection came up."""

    def on_disconnect(self, stream: TcpStream) -> None:
        """A stream connection was lost."""

    def on_tick(self, now: int) -> None:
        """Periodic work (keep-alives, re-requests); called on every :meth:`poll`."""

    # ---- loop

    def poll(self, timeout: float = 0.05, max_datagrams: int = 10_000) -> int:
        """Wait up to ``timeout`` s for data, handle everything queued; returns records handled."""
        if self._closed:
            return 0
        mono = time.monotonic()
        for st in self._streams:
            if st.maintain(mono):
                self.stats.connects += 1
                self.on_connect(st)
        readable: list[socket.socket] = list(self._sockets)
        readable += [st.sock for st in self._streams if st.sock is not None]
        wait = timeout
        if any(st.sock is not None and not st.connected for st in self._streams):
            wait = min(timeout, 0.01)  # finishing a connect: look again soon
        n = 0
        if readable:
            try:
                ready, _, _ = select.select(readable, [], [], wait)
            except (OSError, ValueError):
                ready = []
            for s in self._sockets:
                if s in ready:
                    n += self._drain(s, max_datagrams - n)
            for st in self._streams:
                if st.sock is not None and st.sock in ready and st.connected:
                    n += self._read_stream(st)
        elif wait > 0:
            time.sleep(wait)
        now = time.monotonic_ns()
        self.on_tick(now)
        self.sink.check_stale(now)
        self.sink.publisher.service()
        return n

    def _drain(self, sock: socket.socket, budget: int) -> int:
        n = 0
        limit = self.max_datagram
        while n < budget:
            try:
                size, addr = sock.recvfrom_into(self._buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                # ICMP errors of earlier sends (e.g. port unreachable) surface here on Linux.
                self._note("socket", f"recv failed: {exc}")
                break
            n += 1
            self.stats.datagrams += 1
            self.stats.bytes += size
            if size > limit:
                self.stats.drop("oversized")
                self._note("oversized", f"datagram from {addr} longer than {limit} bytes")
                continue
            self._handle(sock, bytes(self._view[:size]), addr)
        return n

    def _handle(self, sock: socket.socket, data: bytes, addr: tuple[str, int]) -> None:
        try:
            self.on_datagram(sock, data, addr, time.monotonic_ns())
        except DatagramError as exc:
            self.stats.drop(exc.reason)
            self._note(exc.reason, f"dropped datagram from {addr[0]}:{addr[1]}: {exc}")

    def _read_stream(self, st: TcpStream) -> int:
        data = st.recv()
        if data is None:
            self.stats.disconnects += 1
            log.warning("%s: connection to %s:%d lost", self.protocol, st.host, st.port)
            self.on_disconnect(st)
            return 0
        if not data:
            return 0
        self.stats.bytes += len(data)
        try:
            self.on_stream_data(st, data, time.monotonic_ns())
        except DatagramError as exc:
            self.stats.drop(exc.reason)
            self._note(exc.reason, f"dropped stream data from {st.host}:{st.port}: {exc}")
        return 1

    def _note(self, key: str, message: str) -> None:
        # At most one log line per reason and second: a flood of garbage must not flood the log.
        now = time.monotonic()
        if now - self._last_log.get(key, 0.0) >= 1.0:
            self._last_log[key] = now
            log.warning("%s: %s", self.protocol, message)

    def run(self, stop: threading.Event, *, duration: float | None = None) -> None:
        """Poll until ``stop`` is set (or ``duration`` s have passed)."""
        end = None if duration is None else time.monotonic() + duration
        while not stop.is_set():
            if end is not None and time.monotonic() >= end:
                break
            self.poll(0.05)

    def close(self) -> None:
        """Close every socket and stream (the publisher stays open: it belongs to the caller)."""
        if self._closed:
            return
        self._closed = True
        for s in self._sockets:
            s.close()
        for st in self._streams:
            st.close()

    def __enter__(self) -> Receiver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
