"""AR / robot side: ask the tracking service for object poses, and tell it what to track.

Needs only the base install (zenoh, msgpack, numpy and :mod:`vipose.protocol`).

Poses are ``T_co`` (object -> camera: ``x_cam = R x_obj + t``), in the rig's
camera optical frame (x right, y down, z forward), metres; a returned
:class:`~vipose.protocol.ObjectPose` has ``position`` [x, y, z],
``orientation`` [x, y, z, w] (unit quaternion) and ``.matrix()`` (4x4
float64). Stamps are integer nanoseconds on the rig's sensor clock.

Keys used (``<p>`` the prefix): ``<p>/<rig>/objects`` (list),
``<p>/<rig>/objects/<obj>/pose`` (get with optional ``?at=<stamp_ns>``, and
the stream :meth:`PoseClient.watch` subscribes to), ``.../init``, ``.../reset``;
``<p>/@service/<instance>/stats`` (:meth:`PoseClient.service_stats`).

Errors (both subclasses of :class:`PoseClientError`):

- :class:`NoServiceError`: no service answered within the timeout. No
  ``vipose-service start`` is running with the same ``--prefix``, or this
  client cannot reach it (check ``--connect`` / ``--listen``), or it does not
  serve this rig. The query is sent once, when a queryable is known to match
  (or at the deadline), so an init is never sent twice.
- :class:`ServiceError`: the service answered with an error: an
  ``ErrorReply`` (``query.reply_err``: bad request, unknown object, ...;
  ``code`` is its code) or a ``Reply(ok=False)`` (a refused init / reset;
  ``code`` is ``"refused"``, ``reply`` the Reply). The message is the
  service's own.

A reply that does not decode as the expected message raises ServiceError with
code ``"bad_reply"``: a service and client of incompatible versions.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import zenoh

from vipose.protocol import (
    ErrorReply,
    InitRequest,
    Message,
    ObjectList,
    ObjectPose,
    ProtocolError,
    RemoveRequest,
    Reply,
    ResetRequest,
    ServiceStats,
    codec,
)
from vipose.protocol.keys import (
    KeyKind,
    attachment_instance,
    init_key,
    objects_key,
    parse_key,
    pose_key,
    pose_selector,
    remove_key,
    reset_key,
    token_attachment,
    validate_id,
    wildcard,
)
from vipose.protocol.messages import MESH_FORMATS
from vipose.protocol.poses import pose_from_matrix, quat_normalize

from ._zenoh import SessionOrOptions, matching, open_session

__all__ = [
    "DEFAULT_INIT_TIMEOUT",
    "DEFAULT_TIMEOUT",
    "NoServiceError",
    "PoseClient",
    "PoseClientError",
    "PoseWatch",
    "ServiceError",
    "mesh_format_of",
]

log = logging.getLogger(__name__)

DEFAULT_TIMEOUT = 2.0
"""Seconds a query waits for the service (list, get, reset)."""
DEFAULT_INIT_TIMEOUT = 10.0
"""Seconds an init waits: the service loads (and may simplify) the mesh first."""

_POLL_S = 0.01
_MESH_SUFFIXES = {f".{f}": f for f in MESH_FORMATS}


class PoseClientError(Exception):
    """Base of the pose client's errors."""


class NoServiceError(PoseClientError, TimeoutError):
    """No vipose service answered within the timeout (see the module docstring).

    Attributes:
        key: the key expression that was queried.
        timeout: seconds waited.
    """

    def __init__(self, key: str, timeout: float) -> None:
        self.key, self.timeout = key, timeout
        super().__init__(
            f"no vipose service answered {key} within {timeout:g} s: start one "
            "(`vipose-service start` with the same --prefix) and check that --connect / "
            "--listen reach it"
        )


class ServiceError(PoseClientError):
    """The service answered with an error.

    Attributes:
        code: the ErrorReply code (bad_request, not_found, conflict, unavailable,
            internal, forbidden: no or a wrong control token), ``"refused"`` for
            Reply(ok=False), ``"bad_reply"`` for an undecodable answer, ``"error"``
            for an error reply that is not an ErrorReply (its text is the message).
        message: the service's message.
        key: the key expression that was queried.
        reply: the Reply for ``"refused"``, else None.
    """

    def __init__(self, code: str, message: str, key: str, reply: Reply | None = None) -> None:
        self.code, self.message, self.key, self.reply = code, message, key, reply
        super().__init__(f"{key}: {code}: {message}")


def mesh_format_of(path: str | Path) -> str:
    """Mesh format (obj, ply, glb, gltf, stl) from a file name; ValueError if unknown."""
    suffix = Path(path).suffix.lower()
    if suffix not in _MESH_SUFFIXES:
        raise ValueError(f"{path}: unknown mesh format {suffix!r}; expected one of "
                         f"{', '.join(sorted(_MESH_SUFFIXES))}")
    return _MESH_SUFFIXES[suffix]


def _pose_args(
    pose: Any, position: Any, orientation: Any, what: str
) -> tuple[np.ndarray, np.ndarray]:
    """(position [3] m, quaternion [4] xyzw) from a 4x4 ``pose`` or position + orientation."""
    if pose is not None:
        if position is not None or orientation is not None:
            raise ValueError(f"{what}: give pose or position + orientation, not both")
        T = np.asarray(pose, dtype=np.float64)
        if T.shape == (7,):  # x y z qx qy qz qw, the CLI's --pose
            return T[:3].copy(), quat_normalize(T[3:])
        if T.shape != (4, 4):
            raise ValueError(f"{what}: pose must be 4x4 (T_co) or 7 numbers, got {T.shape}")
        return pose_from_matrix(T)
    if position is None or orientation is None:
        raise ValueError(f"{what}: needs pose (4x4 T_co) or position and orientation")
    # Normalise here: a quaternion typed by hand with 4 decimals is off by > 1e-3.
    return np.asarray(position, dtype=np.float64).reshape(3), quat_normalize(orientation)


class PoseWatch:
    """A subscription to pose streams: iterate it, or give :meth:`PoseClient.watch`
    a callback.

    Iterating yields :class:`ObjectPose` in arrival order from a bounded queue
    (``queue_size``). When the consumer falls behind, the *oldest* queued pose is
    dropped so the newest always gets through (latest wins); ``dropped`` counts
    them. Undecodable samples are counted in ``decode_errors`` and skipped.
    With ``require_service``, only samples whose attachment names a live service
    instance (one whose liveliness token ``<prefix>/@service/<instance>`` is up)
    are taken; the others are counted in ``untrusted`` and skipped. That stops
    samples from other peers that do not claim to be the service (a replayed
    recording, a test tool, a naive forger); Zenoh does not authenticate the
    attachment, so only access control stops a peer that copies it
    (docs/security.md).
    With a callback, poses are handed to it on Zenoh's thread: keep it short
    (no blocking, no Zenoh calls); its exceptions are logged and counted in
    ``callback_errors``.

    Attributes:
        key: the subscribed key expression.
        received: poses received (decoded).
        dropped: poses dropped because the queue was full.
        decode_errors: samples that were not valid ObjectPose payloads.
        callback_errors: exceptions raised by the callback.
        untrusted: samples refused by ``require_service``.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        prefix: str,
        callback: Callable[[ObjectPose], Any] | None,
        queue_size: int,
        require_service: bool = False,
    ) -> None:
        if queue_size < 1:
            raise ValueError("queue_size must be >= 1")
        self.key = key
        self._prefix = prefix
        self._callback = callback
        self._queue: collections.deque[ObjectPose] = collections.deque(maxlen=queue_size)
        self._cond = threading.Condition()
        self._closed = False
        self.received = 0
        self.dropped = 0
        self.decode_errors = 0
        self.callback_errors = 0
        self.untrusted = 0
        self._live: set[str] | None = None
        self._tokens = None
        if require_service:
            self._live = set()
            # history: the tokens already up are delivered first, then changes
            self._tokens = session.liveliness().declare_subscriber(
                f"{prefix}/@service/*", self._on_token, history=True)
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_token(self, sample: zenoh.Sample) -> None:
        try:
            parsed = parse_key(str(sample.key_expr), prefix=self._prefix)
        except ProtocolError:
            return
        if parsed.kind is not KeyKind.SERVICE or self._live is None:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self._live.add(str(parsed.instance))
        else:
            self._live.discard(str(parsed.instance))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            pose = codec.decode(sample.payload.to_bytes(), ObjectPose)
            parsed = parse_key(str(sample.key_expr), prefix=self._prefix)
            if (parsed.rig, parsed.obj) != (pose.rig, pose.object):
                raise ProtocolError(f"ObjectPose of {pose.rig}/{pose.object} on "
                                    f"{sample.key_expr}")
        except ProtocolError as exc:
            self.decode_errors += 1
            log.debug("dropped a bad pose sample on %s: %s", sample.key_expr, exc)
            return
        if self._live is not None:
            att = sample.attachment
            if attachment_instance(att.to_bytes() if att is not None else None) \
                    not in self._live:
                self.untrusted += 1
                log.debug("dropped a pose on %s not from a live service", sample.key_expr)
                return
        self.received += 1
        if self._callback is not None:
            try:
                self._callback(pose)
            except Exception:
                self.callback_errors += 1
                log.exception("pose callback failed")
            return
        with self._cond:
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1  # deque(maxlen) drops the oldest on append
            self._queue.append(pose)
            self._cond.notify()

    def get(self, timeout: float | None = None) -> ObjectPose | None:
        """The next pose, waiting up to ``timeout`` seconds (None: forever);
        None on timeout or once closed."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._queue:
                if self._closed:
                    return None
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                # Bounded waits so Ctrl-C reaches the main thread promptly.
                self._cond.wait(0.2 if remaining is None else min(remaining, 0.2))
            return self._queue.popleft()

    def __iter__(self) -> Iterator[ObjectPose]:
        while True:
            pose = self.get()
            if pose is None:
                return
            yield pose

    def close(self) -> None:
        """Undeclare the subscriber; a waiting iterator ends. Idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        for declared in (self._sub, self._tokens):
            try:
                if declared is not None:
                    declared.undeclare()
            except Exception:  # session already closed
                pass

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    def __enter__(self) -> PoseWatch:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class PoseClient:
    """Queries and subscriptions to a vipose tracking service (module docstring).

    Example::

        with PoseClient({"connect": ["tcp/192.168.1.10:7447"]}) as client:
            client.init("drone1", "mug", "mug.glb", position=[0, 0, 0.5],
                        orientation=[0, 0, 0, 1])
            print(client.get_pose("drone1", "mug").matrix())
            for pose in client.watch("drone1", "mug"):
                ...
    """

    def __init__(
        self,
        session_or_options: SessionOrOptions,
        prefix: str | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        *,
        init_timeout: float = DEFAULT_INIT_TIMEOUT,
        control_token: str | None = None,
    ) -> None:
        """
        Args:
            session_or_options: an open ``zenoh.Session`` (borrowed) or Zenoh
                options (argparse namespace from ``add_zenoh_arguments``, a
                mapping, ``ZenohOptions``): a session is opened and closed with
                the client.
            prefix: key prefix; None: the options' ``--prefix``, else ``vipose``.
            timeout: seconds list / get / reset wait for the service.
            init_timeout: seconds init waits (mesh loading takes a while).
            control_token: sent in the Zenoh attachment of init / reset / remove (a
                service with ``security.control_tokens`` answers ``forbidden``
                without one of them; docs/security.md). Read it from a file
                (:func:`vipose.clients.tokens.read_token_file`), not from code.

        Raises:
            ProtocolError: bad options or prefix. zenoh.ZError: no session.
        """
        if not timeout > 0 or not init_timeout > 0:
            raise ValueError("timeouts must be > 0")
        self.timeout = float(timeout)
        self.init_timeout = float(init_timeout)
        self._control_attachment = token_attachment(control_token) \
            if control_token is not None else None
        self.session, self._owned, self.prefix = open_session(session_or_options, prefix)
        self._watches: list[PoseWatch] = []
        self._closed = False

    # --------------------------------------------------------------- queries

    def _query(
        self,
        key: str,
        selector: str,
        expected: type[Message],
        payload: bytes | None,
        timeout: float | None,
        control: bool = False,
    ) -> Message:
        """Send one query once a queryable matches; decode the first answer.
        ``control``: an init / reset / remove (carries the control token)."""
        timeout = self.timeout if timeout is None else float(timeout)
        remaining = self._wait_for_queryable(key, timeout)
        kwargs: dict[str, Any] = {"timeout": remaining}
        if payload is not None:
            kwargs["payload"] = payload
        if control and self._control_attachment is not None:
            kwargs["attachment"] = self._control_attachment
        for reply in self.session.get(selector, **kwargs):
            return _decode_reply(reply, key, expected)
        raise NoServiceError(key, timeout)

    def _wait_for_queryable(self, key: str, timeout: float) -> float:
        """Wait until a queryable matches ``key``; the seconds left of ``timeout``.

        A querier knows whether any queryable matches. Waiting for one (a service
        starting, routes still propagating after the session opened) lets the
        query go out exactly once instead of being retried. Raises NoServiceError.
        """
        if self._closed:
            raise RuntimeError("PoseClient is closed")
        deadline = time.monotonic() + timeout
        querier = self.session.declare_querier(key)
        try:
            while not matching(querier) and time.monotonic() < deadline:
                time.sleep(_POLL_S)
        finally:
            querier.undeclare()
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise NoServiceError(key, timeout)
        return remaining

    def list_objects(self, rig: str, *, timeout: float | None = None) -> ObjectList:
        """The objects registered on ``rig`` with their status (``ObjectList``).

        Raises NoServiceError, ServiceError.
        """
        key = objects_key(validate_id(rig, "rig"), prefix=self.prefix)
        out = self._query(key, key, ObjectList, None, timeout)
        assert isinstance(out, ObjectList)
        return out

    def get_pose(
        self, rig: str, obj: str, at_ns: int | None = None, *, timeout: float | None = None
    ) -> ObjectPose:
        """The latest pose of ``obj`` on ``rig`` or, with ``at_ns`` (integer ns on the
        rig's clock), the service's prediction for that time.

        Check ``status`` (tracking, lost, uninitialised, stale) before using the
        pose. Raises NoServiceError, ServiceError (e.g. ``not_found``).
        """
        key = pose_key(rig, obj, prefix=self.prefix)
        selector = pose_selector(rig, obj, at_ns, prefix=self.prefix)
        out = self._query(key, selector, ObjectPose, None, timeout)
        assert isinstance(out, ObjectPose)
        return out

    def init(
        self,
        rig: str,
        obj: str,
        mesh: str | Path | None = None,
        *,
        mesh_bytes: bytes | None = None,
        mesh_format: str | None = None,
        catalogue: str | None = None,
        pose: Any = None,
        position: Any = None,
        orientation: Any = None,
        stamp_ns: int | None = None,
        model: str | None = None,
        mesh_scale: float = 1.0,
        colour: Any = None,
        timeout: float | None = None,
    ) -> Reply:
        """Start tracking ``obj`` on ``rig`` from an initial pose.

        The mesh is one of: ``mesh`` (a file path; format from its suffix),
        ``mesh_bytes`` + ``mesh_format`` (obj, ply, glb, gltf, stl), or
        ``catalogue`` (the id of a mesh the service knows).

        Args:
            pose: initial ``T_co`` as a 4x4 matrix (or 7 numbers x y z qx qy qz qw);
                or give ``position`` [3] (m) and ``orientation`` [4] (xyzw).
            stamp_ns: frame time the pose holds at, integer ns, rig clock. None
                sends 0: "no particular frame" (the service applies it to the next
                frame it processes).
            model: tracking network id, None for the service's default.
            mesh_scale: mesh units -> metres (0.001 for millimetres).
            colour: the object's uniform colour, sRGB (r, g, b) each in [0, 1]
                (8-bit values / 255): the service renders the mesh in it, instead
                of its texture or colours; None keeps the mesh's.
            timeout: seconds to wait (default ``init_timeout``).

        Returns:
            The service's Reply (ok; ``details`` may say e.g. mesh_faces, and
            ``colouring``; ``warning`` when the mesh has no colour at all).

        Raises:
            ServiceError: refused (code "refused", message = Reply.error) or
            rejected (ErrorReply). NoServiceError. ValueError: bad arguments.
        """
        sources = sum(x is not None for x in (mesh, mesh_bytes, catalogue))
        if sources != 1:
            raise ValueError("init needs exactly one of mesh (path), mesh_bytes or catalogue")
        if isinstance(mesh, (bytes, bytearray, memoryview)):
            raise ValueError("mesh is a file path; pass file contents as mesh_bytes= with "
                             "mesh_format=")
        if mesh is not None:
            mesh_format = mesh_format or mesh_format_of(mesh)
            try:
                mesh_bytes = Path(mesh).read_bytes()
            except OSError as exc:
                raise ValueError(f"{mesh}: cannot read the mesh: {exc.strerror or exc}") from None
        elif mesh_bytes is not None and mesh_format is None:
            raise ValueError("mesh_bytes needs mesh_format (obj, ply, glb, gltf, stl)")
        p, q = _pose_args(pose, position, orientation, "init")
        req = InitRequest(
            object=validate_id(obj, "object"), stamp_ns=0 if stamp_ns is None else stamp_ns,
            position=p, orientation=q, mesh_bytes=mesh_bytes, mesh_format=mesh_format,
            catalogue=catalogue, mesh_scale=mesh_scale, model=model, colour=colour,
        )
        key = init_key(rig, obj, prefix=self.prefix)
        out = self._query(key, key, Reply, codec.encode(req),
                          self.init_timeout if timeout is None else timeout, control=True)
        assert isinstance(out, Reply)
        return out

    def reset(
        self,
        rig: str,
        obj: str,
        pose: Any = None,
        *,
        position: Any = None,
        orientation: Any = None,
        stamp_ns: int | None = None,
        timeout: float | None = None,
    ) -> Reply:
        """Re-initialise a tracked object's pose (after a loss, from a detector).

        ``pose`` / ``position`` + ``orientation`` and ``stamp_ns`` as in
        :meth:`init`. Returns the Reply; raises ServiceError, NoServiceError.
        """
        p, q = _pose_args(pose, position, orientation, "reset")
        req = ResetRequest(object=validate_id(obj, "object"),
                           stamp_ns=0 if stamp_ns is None else stamp_ns,
                           position=p, orientation=q)
        key = reset_key(rig, obj, prefix=self.prefix)
        out = self._query(key, key, Reply, codec.encode(req), timeout, control=True)
        assert isinstance(out, Reply)
        return out

    def remove(self, rig: str, obj: str, *, reason: str = "",
               timeout: float | None = None) -> Reply:
        """Stop tracking ``obj`` on ``rig``; the service forgets it (mesh, pose, state).

        Returns the Reply; raises ServiceError (``not_found`` for an object the
        service does not have), NoServiceError.
        """
        req = RemoveRequest(object=validate_id(obj, "object"), reason=reason)
        key = remove_key(rig, obj, prefix=self.prefix)
        out = self._query(key, key, Reply, codec.encode(req), timeout, control=True)
        assert isinstance(out, Reply)
        return out

    def service_stats(self, instance: str | None = None, *,
                      timeout: float | None = None) -> list[ServiceStats]:
        """The counters and per-stage latencies (seconds) of the service ``instance``
        (None: of every instance that answers within ``timeout``), sorted by instance.

        Raises NoServiceError (none answered), ServiceError (a bad answer).
        """
        if instance is not None:
            validate_id(instance, "instance")
        if self._closed:
            raise RuntimeError("PoseClient is closed")
        key = wildcard(KeyKind.STATS, instance=instance, prefix=self.prefix)
        timeout = self.timeout if timeout is None else float(timeout)
        deadline = time.monotonic() + timeout
        out: dict[str, ServiceStats] = {}
        # A querier never reports a match for a wildcard under ``@service``, so the
        # query (read-only, safe to repeat) is sent again until someone answers, each
        # time waiting twice as long (a busy service may take over 0.5 s to answer).
        wait = 0.5
        while not out:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise NoServiceError(key, timeout)
            attempt, wait = min(remaining, wait), wait * 2
            for reply in self.session.get(key, timeout=attempt):
                msg = _decode_reply(reply, key, ServiceStats)
                assert isinstance(msg, ServiceStats)
                out[msg.instance] = msg
        return [out[k] for k in sorted(out)]

    # ---------------------------------------------------------- subscription

    def watch(
        self,
        rig: str,
        obj: str | None = None,
        callback: Callable[[ObjectPose], Any] | None = None,
        *,
        queue_size: int = 16,
        require_service: bool = False,
    ) -> PoseWatch:
        """Subscribe to the pose stream of ``obj`` on ``rig`` (None: every object of
        the rig). Returns a :class:`PoseWatch`: iterate it, or pass ``callback``.
        ``require_service``: take only poses a live service instance published
        (:class:`PoseWatch`). Close it (or use ``with``); :meth:`close` closes the
        client's watches."""
        if self._closed:
            raise RuntimeError("PoseClient is closed")
        validate_id(rig, "rig")
        if obj is not None:
            validate_id(obj, "object")
        key = wildcard("pose", rig=rig, obj=obj, prefix=self.prefix)
        w = PoseWatch(self.session, key, self.prefix, callback, queue_size, require_service)
        self._watches.append(w)
        return w

    # ------------------------------------------------------------- lifecycle

    def close(self) -> None:
        """Close the watches and an owned session. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for w in self._watches:
            w.close()
        if self._owned:
            self.session.close()

    def __enter__(self) -> PoseClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _decode_reply(reply: zenoh.Reply, key: str, expected: type[Message]) -> Message:
    if reply.ok is None:
        data = reply.err.payload.to_bytes() if reply.err is not None else b""
        try:
            err = codec.decode(data, ErrorReply)
        except ProtocolError:
            text = data.decode("utf-8", "replace").strip() or "(empty error reply)"
            raise ServiceError("error", text, key) from None
        raise ServiceError(err.code, err.message, key)
    try:
        msg = codec.decode(reply.ok.payload.to_bytes(), expected)
    except ProtocolError as exc:
        raise ServiceError("bad_reply", f"not a valid {expected.__name__}: {exc}", key) from None
    if isinstance(msg, Reply) and not msg.ok:
        raise ServiceError("refused", msg.error or "refused", key, reply=msg)
    return msg
