"""Policies over a websocket: evaluate a model served elsewhere, or serve any CoMani policy.

The wire format is the openpi one: msgpack messages in which every numpy array is a map
``{"__ndarray__": true, "data": <raw bytes>, "dtype": "<f4", "shape": [H, 7]}`` (and a numpy
scalar ``{"__npgeneric__": true, "data": value, "dtype": ...}``), so nothing is pickled and any
language can speak it. A session:

1. the client connects; the server sends its metadata ``{"protocol": "comani/1", "name": ...,
   "observation_keys": [...], "control": "absolute", "point_mode": "sample"}`` (``point_mode``:
   how the evaluator must perceive entity points for it, comani.protocol; absent: "sample");
2. ``reset``: the client sends ``{"__comani__": "reset", "instruction": ..., "graph": {...}}``,
   the server answers ``{"ok": true}``;
3. ``infer``: the client sends the observation dict (plus ``"prompt"``: the active instruction),
   the server answers ``{"actions": (H, 7), "progress": float}``;
4. ``seed`` (sent by ``comani evaluate --isolate``'s client only): ``{"__comani__": "seed",
   "seed": int}`` calls the policy's ``set_seed`` if it has one, answered ``{"ok": true}``;
5. a server-side exception is answered with ``{"__error__": "<message>"}``, which fails that
   episode on the client with the server's message; so is a request the server cannot read
   (not msgpack, a text or empty frame, an array whose bytes do not fit its shape and dtype),
   and the connection stays open.

Every request carries ``"__id__"`` (an increasing integer) and the server echoes it in its
answer, so a client never takes the answer to an earlier request for the current one; after a
timeout the client also drops the connection and reconnects on its next request. A lost
connection or a timeout raises :class:`RemoteConnectionError`, an infrastructure error: the
runner records the episode as not evaluated (a rerun plays it again), not as a policy failure.

``variant="openpi"`` speaks to a stock openpi policy server instead (e.g. π0.5): no reset
messages, and the observation is renamed to openpi's LIBERO keys (see :func:`to_openpi_obs`).
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable, Mapping
from contextlib import ExitStack, nullcontext, suppress
from typing import Any
from urllib.parse import urlparse

import numpy as np

from comani.errors import CoManiError, CoManiValueError
from comani.evaluation.errors import InfrastructureError
from comani.protocol import DEFAULT_POINT_MODE, POINT_MODES, Policy, declared_point_mode
from comani.tasks import Action, Entity, Modifier, PaperIndex, Subtask, Suite

PROTOCOL = "comani/1"
DEFAULT_URL = "ws://127.0.0.1:8000"
#: Big enough for a 224x224 RGB-D frame plus a scene point cloud; websockets defaults to 1 MiB.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
VARIANTS = ("comani", "openpi")


class RemotePolicyError(CoManiError, RuntimeError):
    """The policy server could not be reached, or it failed to answer a request."""


class RemoteConnectionError(RemotePolicyError, InfrastructureError):
    """No answer: the server is unreachable, the connection was lost, or a reply timed out."""


class ServeError(CoManiError, ValueError):
    """``comani serve`` cannot start (the port is taken, the policy cannot be built)."""


# ------------------------------------------------------------------------------------------
# Encoding
# ------------------------------------------------------------------------------------------

def _pack_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "O":  # entity names arrive as object arrays of str
            value = value.astype(str)
        if value.dtype.kind in "Vc":
            raise TypeError(f"cannot send an array of dtype {value.dtype} over the wire")
        array = np.ascontiguousarray(value)
        return {"__ndarray__": True, "data": array.tobytes(), "dtype": array.dtype.str,
                "shape": list(array.shape)}
    if isinstance(value, np.generic):
        return {"__npgeneric__": True, "data": value.item(), "dtype": value.dtype.str}
    raise TypeError(f"cannot send a {type(value).__name__} over the wire")


def _unpack_hook(value: dict[Any, Any]) -> Any:
    if value.get("__ndarray__"):
        dtype = np.dtype(value["dtype"])
        return np.frombuffer(value["data"], dtype=dtype).reshape(value["shape"]).copy()
    if value.get("__npgeneric__"):
        return np.dtype(value["dtype"]).type(value["data"])
    return value


def packb(message: Any) -> bytes:
    """msgpack with explicit (dtype, shape, bytes) numpy arrays."""
    import msgpack

    return msgpack.packb(message, default=_pack_default, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    import msgpack

    return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False)


def subtask_from_dict(data: Mapping[str, Any], instruction: str) -> Subtask:
    """Inverse of ``Subtask.to_dict`` (plus the instruction, which travels beside it)."""
    target = data.get("target")
    atomic = data.get("atomic_paper_index")
    return Subtask(Action.parse(data["action"]), Modifier.parse(data["modifier"]),
                   Entity.parse(data["patient"]), Entity.parse(target) if target else None,
                   instruction, atomic=PaperIndex(Suite.MOD, int(atomic))
                   if atomic is not None else None)


#: The cameras openpi's LIBERO example reads (agentview and wrist).
OPENPI_IMAGE_KEYS = ("front_rgb", "wrist_rgb")


def to_openpi_obs(obs: Mapping[str, Any], prompt: str) -> dict[str, Any]:
    """CoMani observation -> openpi's LIBERO example keys.

    ``observation/image`` is the front camera's RGB (LIBERO's agentview),
    ``observation/wrist_image`` the wrist camera's, ``observation/state`` is TCP position (3),
    TCP axis-angle (3) and fingertip distance (1). A server fine-tuned on other keys needs its
    own mapping: subclass :class:`RemotePolicy` and override ``encode_obs``.
    """
    from comani.sim.rotations import quat_to_rotvec

    state = np.concatenate([np.asarray(obs["eef_pos"], float),
                            quat_to_rotvec(np.asarray(obs["eef_quat"], float)),
                            np.asarray(obs["gripper_opening"], float).reshape(1)])
    return {"observation/image": np.asarray(obs["front_rgb"], np.uint8),
            "observation/wrist_image": np.asarray(obs["wrist_rgb"], np.uint8),
            "observation/state": state.astype(np.float32), "prompt": prompt}


# ------------------------------------------------------------------------------------------
# Client
# ------------------------------------------------------------------------------------------

class RemotePolicy:
    """A :class:`~comani.protocol.Policy` whose ``reset``/``infer`` run on a policy server."""

    def __init__(self, url: str = DEFAULT_URL, *, variant: str = "comani",
                 timeout_s: float = 60.0) -> None:
        if variant not in VARIANTS:
            raise CoManiValueError(f"unknown remote variant {variant!r}; choose one of: "
                                   f"{', '.join(VARIANTS)}")
        if urlparse(url).scheme not in ("ws", "wss"):
            raise CoManiValueError(
                f"policy server URL must start with ws:// or wss://, got {url!r}"
            )
        self.url, self.variant, self.timeout_s = url, variant, timeout_s
        self._prompt = ""
        self._last_id = 0
        self._connection: ExitStack | None = None
        self._ws: Any = None
        self.metadata: dict[str, Any] = self._open()
        # openpi's LIBERO inputs always include the two camera images
        needed = set(OPENPI_IMAGE_KEYS) if variant == "openpi" else set()
        self.observation_keys = frozenset(self.metadata.get("observation_keys", ())) | needed
        self.control: str = self.metadata.get("control",
                                              "delta" if variant == "openpi" else "absolute")
        #: The served policy's point mode (comani.protocol), as its server declares it.
        self.point_mode: str = str(self.metadata.get("point_mode", DEFAULT_POINT_MODE))
        if self.point_mode not in POINT_MODES:
            raise RemotePolicyError(f"the policy server at {url} declares point_mode "
                                    f"{self.point_mode!r}, not one of {', '.join(POINT_MODES)}")

    def reset(self, instruction: str, graph: Subtask) -> None:
        self._prompt = instruction
        if self.variant == "comani":
            self._request({"__comani__": "reset", "instruction": instruction,
                           "graph": graph.to_dict()})

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        return self._request(self.encode_obs(obs))

    def encode_obs(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        if self.variant == "openpi":
            return to_openpi_obs(obs, self._prompt)
        return {**obs, "prompt": self._prompt}

    def _open(self) -> dict[str, Any]:
        """Connect and read the server's metadata (an ``__error__`` there: it cannot serve)."""
        self._connection = ExitStack()  # websockets >= 15 wants connections opened with `with`
        self._ws = self._connection.enter_context(_connect(self.url, self.timeout_s))
        metadata = self._receive()
        if "__error__" in metadata:
            self._drop()
            raise RemotePolicyError(f"policy server at {self.url} cannot serve: "
                                    f"{metadata['__error__']}")
        return metadata

    def _drop(self) -> None:
        """Forget the connection (after a timeout its next reply would answer an old request)."""
        if self._connection is not None:
            with suppress(Exception):  # already broken; the next request reconnects
                self._connection.close()
        self._connection = self._ws = None

    def _request(self, message: Mapping[str, Any]) -> dict[str, Any]:
        if self._ws is None:
            self.metadata = self._open()
        self._last_id += 1
        payload = dict(message)
        if self.variant == "comani":  # a stock openpi server would not echo it
            payload["__id__"] = self._last_id
        try:
            self._ws.send(packb(payload))
        except TypeError as exc:  # an observation the wire cannot carry: the caller's fault
            raise RemotePolicyError(str(exc)) from None
        except Exception as exc:
            self._drop()
            raise RemoteConnectionError(f"lost the policy server at {self.url}: {exc}") from None
        answer = self._receive()
        while answer.get("__id__", self._last_id) != self._last_id:  # a late, stale answer
            answer = self._receive()
        answer.pop("__id__", None)
        if "__error__" in answer:
            raise RemotePolicyError(f"policy server at {self.url} failed: {answer['__error__']}")
        return answer

    def _receive(self) -> dict[str, Any]:
        try:
            answer = unpackb(self._ws.recv(timeout=self.timeout_s))
        except TimeoutError:
            self._drop()
            raise RemoteConnectionError(
                f"policy server at {self.url} sent nothing for {self.timeout_s:g} s "
                "(timeout_s); reconnecting on the next request") from None
        except Exception as exc:
            self._drop()
            raise RemoteConnectionError(
                f"lost the policy server at {self.url}: {type(exc).__name__}: {exc}") from None
        if not isinstance(answer, dict):
            raise RemotePolicyError(f"policy server at {self.url} sent a "
                                    f"{type(answer).__name__}, not a message")
        return answer

    def close(self) -> None:
        self._drop()


def _connect(url: str, timeout_s: float) -> Any:
    try:
        from websockets.sync.client import connect
    except ImportError:
        raise RemotePolicyError("the remote policy needs websockets (a CoMani dependency): "
                                "pip install 'websockets>=12'") from None
    try:
        # proxy=None: never route a policy connection through an HTTP proxy from the environment
        return connect(url, max_size=MAX_MESSAGE_BYTES, compression=None, open_timeout=timeout_s,
                       proxy=None)
    except Exception as exc:
        raise RemoteConnectionError(
            f"cannot reach a policy server at {url} ({type(exc).__name__}: {exc}); start one with "
            "`comani serve --policy NAME --port 8000`, or pass the right url"
        ) from exc


def make_policy(checkpoint: str | None = None, variant: str | None = None,
                url: str = DEFAULT_URL, timeout_s: float = 60.0) -> RemotePolicy:
    """Registry factory (``--policy remote``). ``checkpoint`` is unused: the server owns the
    weights (pass it anyway to label the run); ``variant`` is ``comani`` (default) or ``openpi``."""
    return RemotePolicy(url, variant=variant or "comani", timeout_s=timeout_s)


def declarations_of(variant: str | None = None, url: str = DEFAULT_URL, timeout_s: float = 60.0,
                    **_: Any) -> dict[str, Any]:
    """The served policy's point mode and observation keys, asked of the server (one
    connection) before the run starts: a Point Policy served remotely needs tracked points, a
    served policy reading privileged state marks its run, and the run's identity says both."""
    remote = RemotePolicy(url, variant=variant or "comani", timeout_s=timeout_s)
    try:
        return {"point_mode": remote.point_mode, "observation_keys": remote.observation_keys}
    finally:
        remote.close()


make_policy.declarations_of = declarations_of  # type: ignore[attr-defined]


# ------------------------------------------------------------------------------------------
# Server
# ------------------------------------------------------------------------------------------

class PolicyServer:
    """Serves a CoMani policy over a websocket.

    Given a policy *instance*, every connection shares it and requests are serialised with a
    lock; a policy keeps per-episode history, so two evaluation workers sharing it would corrupt
    each other's episodes. Given a zero-argument *factory* instead, each connection gets its
    own policy (``comani serve`` does this), so ``--workers N`` may share one server.
    """

    def __init__(self, policy: Policy | Callable[[], Policy], host: str = "127.0.0.1",
                 port: int = 8000, name: str = "policy") -> None:
        from websockets.sync.server import serve

        is_instance = not isinstance(policy, type) and callable(getattr(policy, "infer", None))
        self._shared: Policy | None = policy if is_instance else None
        self._factory: Callable[[], Policy] | None = None if is_instance else policy
        self.name = name
        self._lock = threading.Lock()
        try:
            self._server = serve(self._handle, host, port, max_size=MAX_MESSAGE_BYTES,
                                 compression=None)
        except OSError as exc:
            raise ServeError(f"cannot listen on {host}:{port} ({exc.strerror or exc}); pass "
                             "another --port, or stop what is using it") from None

    @property
    def port(self) -> int:
        return int(self._server.socket.getsockname()[1])

    def _handle(self, connection: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            policy = self._shared if self._shared is not None else self._factory()
        except Exception as exc:  # tell the client why, instead of closing with 1011
            connection.send(packb({"__error__": f"could not build the policy: "
                                                f"{type(exc).__name__}: {exc}"}))
            return
        lock = self._lock if self._shared is not None else nullcontext()
        try:
            connection.send(packb({
                "protocol": PROTOCOL,
                "name": self.name,
                "observation_keys": sorted(getattr(policy, "observation_keys", ())),
                "control": getattr(policy, "control", "absolute"),
                "point_mode": declared_point_mode(policy),
            }))
            for data in connection:
                message, request_id = _read_request(data)
                if "__error__" not in message:
                    with lock:
                        message = _answer(policy, message)
                connection.send(_pack_answer(message, request_id))
        except ConnectionClosed:
            return
        finally:
            if self._shared is None and callable(getattr(policy, "close", None)):
                policy.close()

    def serve_forever(self) -> None:
        self._server.serve_forever()

    def start(self) -> PolicyServer:
        """Serve from a background thread (tests, notebooks); ``close`` stops it."""
        threading.Thread(target=self.serve_forever, daemon=True, name="comani-serve").start()
        return self

    def close(self) -> None:
        self._server.shutdown()

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def _read_request(data: Any) -> tuple[dict[str, Any], Any]:
    """A frame as (message, request id); one the server cannot read becomes an ``__error__``."""
    if isinstance(data, str):
        return {"__error__": "malformed request: a text frame; send msgpack binary frames"}, None
    if not data:
        return {"__error__": "malformed request: an empty frame"}, None
    try:
        message = unpackb(data)
    except Exception as exc:
        return {"__error__": f"malformed request: {type(exc).__name__}: {exc}"}, None
    if not isinstance(message, dict):
        return {"__error__": f"malformed request: a msgpack {type(message).__name__}, not a "
                             "map"}, None
    request_id = message.pop("__id__", None)
    return message, request_id


def _pack_answer(answer: dict[str, Any], request_id: Any) -> bytes:
    if request_id is not None:
        answer = {**answer, "__id__": request_id}
    try:
        return packb(answer)
    except Exception as exc:  # e.g. a policy answering with an object the wire cannot carry
        return packb({"__error__": f"cannot send the answer: {type(exc).__name__}: {exc}",
                      "__id__": request_id})


def _answer(policy: Policy, message: Mapping[str, Any]) -> dict[str, Any]:
    """One request: a reset or an observation; an exception becomes an ``__error__`` answer."""
    try:
        if message.get("__comani__") == "reset":
            policy.reset(message["instruction"],
                         subtask_from_dict(message["graph"], message["instruction"]))
            return {"ok": True}
        if message.get("__comani__") == "seed":  # comani.evaluation.isolation sends it
            if callable(getattr(policy, "set_seed", None)):
                policy.set_seed(int(message["seed"]))
            return {"ok": True}
        out = policy.infer({k: v for k, v in message.items() if k != "prompt"})
        return {key: value for key, value in out.items() if key in ("actions", "progress")}
    except Exception as exc:
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        return {"__error__": f"{type(exc).__name__}: {exc} (at {frame.name}, "
                             f"line {frame.lineno})"}


def serve_policy(policy: Policy | Callable[[], Policy], host: str = "127.0.0.1",
                 port: int = 8000, name: str = "policy") -> None:
    """Serve a policy (or one per connection, from a factory) until interrupted."""
    PolicyServer(policy, host, port, name).serve_forever()
