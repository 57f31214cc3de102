"""Policies over a websocket: evaluate a model served elsewhere, or serve any CoMani policy.

The wire format is the openpi one: msgpack messages in which every numpy array is a map
``{"__ndarray__": true, "data": <raw bytes>, "dtype": "<f4", "shape": [H, 7]}`` (and a numpy
scalar ``{"__npgeneric__": true, "data": value, "dtype": ...}``), so nothing is pickled and any
language can speak it. A session:

1. the client connects; the server sends its metadata ``{"protocol": "comani/1", "name": ...,
   "observation_keys": [...], "control": "absolute"}``;
2. ``reset``: the client sends ``{"__comani__": "reset", "instruction": ..., "graph": {...}}``,
   the server answers ``{"ok": true}``;
3. ``infer``: the client sends the observation dict (plus ``"prompt"``: the active instruction),
   the server answers ``{"actions": (H, 7), "progress": float}``;
4. a server-side exception is answered with ``{"__error__": "<message>"}``, which fails that
   episode on the client with the server's message.

``variant="openpi"`` speaks to a stock openpi policy server instead (e.g. π0.5): no reset
messages, and the observation is renamed to openpi's LIBERO keys (see :func:`to_openpi_obs`).
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable, Mapping
from contextlib import ExitStack, nullcontext
from typing import Any
from urllib.parse import urlparse

import numpy as np

from comani.protocol import Policy
from comani.tasks import Action, Entity, Modifier, PaperIndex, Subtask, Suite

PROTOCOL = "comani/1"
DEFAULT_URL = "ws://127.0.0.1:8000"
#: Big enough for a 224x224 RGB-D frame plus a scene point cloud; websockets defaults to 1 MiB.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
VARIANTS = ("comani", "openpi")


class RemotePolicyError(RuntimeError):
    """The policy server could not be reached, or it failed to answer a request."""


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


def to_openpi_obs(obs: Mapping[str, Any], prompt: str) -> dict[str, Any]:
    """CoMani observation -> openpi's LIBERO example keys.

    ``observation/image`` is the default camera's RGB, ``observation/state`` is TCP position (3),
    TCP axis-angle (3) and fingertip distance (1). A server fine-tuned on other keys needs its
    own mapping: subclass :class:`RemotePolicy` and override ``encode_obs``.
    """
    from comani.sim.rotations import quat_to_rotvec

    state = np.concatenate([np.asarray(obs["eef_pos"], float),
                            quat_to_rotvec(np.asarray(obs["eef_quat"], float)),
                            np.asarray(obs["gripper_opening"], float).reshape(1)])
    return {"observation/image": np.asarray(obs["rgb"], np.uint8),
            "observation/state": state.astype(np.float32), "prompt": prompt}


# ------------------------------------------------------------------------------------------
# Client
# ------------------------------------------------------------------------------------------

class RemotePolicy:
    """A :class:`~comani.protocol.Policy` whose ``reset``/``infer`` run on a policy server."""

    def __init__(self, url: str = DEFAULT_URL, *, variant: str = "comani",
                 timeout_s: float = 60.0) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"unknown remote variant {variant!r}; choose one of: "
                             f"{', '.join(VARIANTS)}")
        if urlparse(url).scheme not in ("ws", "wss"):
            raise ValueError(f"policy server URL must start with ws:// or wss://, got {url!r}")
        self.url, self.variant, self.timeout_s = url, variant, timeout_s
        self._prompt = ""
        self._connection = ExitStack()  # websockets >= 15 wants connections opened with `with`
        self._ws = self._connection.enter_context(_connect(url, timeout_s))
        self.metadata: dict[str, Any] = self._receive()
        # openpi's LIBERO inputs always include the camera image
        needed = {"rgb"} if variant == "openpi" else set()
        self.observation_keys = frozenset(self.metadata.get("observation_keys", ())) | needed
        self.control: str = self.metadata.get("control",
                                              "delta" if variant == "openpi" else "absolute")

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

    def _request(self, message: Mapping[str, Any]) -> dict[str, Any]:
        try:
            self._ws.send(packb(dict(message)))
        except Exception as exc:
            raise RemotePolicyError(f"lost the policy server at {self.url}: {exc}") from exc
        answer = self._receive()
        if "__error__" in answer:
            raise RemotePolicyError(f"policy server at {self.url} failed: {answer['__error__']}")
        return answer

    def _receive(self) -> dict[str, Any]:
        try:
            return unpackb(self._ws.recv(timeout=self.timeout_s))
        except TimeoutError:
            raise RemotePolicyError(
                f"policy server at {self.url} sent nothing for {self.timeout_s:.0f} s") from None
        except Exception as exc:
            raise RemotePolicyError(f"lost the policy server at {self.url}: {exc}") from exc

    def close(self) -> None:
        self._connection.close()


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
        raise RemotePolicyError(
            f"cannot reach a policy server at {url} ({type(exc).__name__}: {exc}); start one with "
            "`comani serve --policy NAME --port 8000`, or pass the right url"
        ) from exc


def make_policy(checkpoint: str | None = None, variant: str | None = None,
                url: str = DEFAULT_URL, timeout_s: float = 60.0) -> RemotePolicy:
    """Registry factory (``--policy remote``). ``checkpoint`` is unused: the server owns the
    weights (pass it anyway to label the run); ``variant`` is ``comani`` (default) or ``openpi``."""
    return RemotePolicy(url, variant=variant or "comani", timeout_s=timeout_s)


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
        self._server = serve(self._handle, host, port, max_size=MAX_MESSAGE_BYTES,
                             compression=None)

    @property
    def port(self) -> int:
        return int(self._server.socket.getsockname()[1])

    def _handle(self, connection: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        policy = self._shared if self._shared is not None else self._factory()
        lock = self._lock if self._shared is not None else nullcontext()
        connection.send(packb({
            "protocol": PROTOCOL,
            "name": self.name,
            "observation_keys": sorted(getattr(policy, "observation_keys", ())),
            "control": getattr(policy, "control", "absolute"),
        }))
        try:
            for data in connection:
                with lock:
                    answer = _answer(policy, unpackb(data))
                connection.send(packb(answer))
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


def _answer(policy: Policy, message: Mapping[str, Any]) -> dict[str, Any]:
    """One request: a reset or an observation; an exception becomes an ``__error__`` answer."""
    try:
        if message.get("__comani__") == "reset":
            policy.reset(message["instruction"],
                         subtask_from_dict(message["graph"], message["instruction"]))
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
