"""Run a policy that is not CoMani's own in a process of its own (``comani evaluate --isolate``).

A policy in the evaluator's process can reach everything the evaluator can: it could patch the
checkers, find the simulator through ``gc`` and move objects onto their goals, or rewrite the
arrays the rollout shares with it. Code that CoMani ships is trusted; anything else (an import
path, an entry-point plugin, a name registered at run time) is, under ``--isolate auto``, built
and served by a child process (:class:`PolicyProcess`) and driven through the websocket client
(:class:`IsolatedPolicy`, a :class:`~policies.remote.RemotePolicy`). The policy's module is
never imported by the evaluator: even the factory's declarations the run needs before any
worker starts (``point_mode``, the default checkpoint) are read by a short-lived child
(:func:`probe_policy`).

The child dies with its parent: it watches its stdin (a pipe only the parent holds) and its
parent's pid, and exits when either goes; :meth:`PolicyProcess.stop` ends it on every normal
or failing path. ``python -m comani.evaluation.isolation serve|probe REQUEST_JSON`` is the
child's entry point (not a user command).
"""

from __future__ import annotations

import importlib.util
import json
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from comani.protocol import Declarations

ISOLATE_MODES = ("auto", "yes", "no")
#: CoMani's own top-level packages: policies built from code in them stay in-process (``auto``).
OWN_PACKAGES = ("comani", "policies")
#: Seconds a child may take to import and build its policy before the start is given up.
STARTUP_TIMEOUT_S = 600.0
#: Seconds :meth:`PolicyProcess.stop` waits after SIGTERM before it sends SIGKILL.
STOP_GRACE_S = 3.0
_PARENT_POLL_S = 0.5
#: The websocket adapter both sides use, named as data: the benchmark does not import the
#: method packages (tests/test_architecture.py), it loads this one by name as the registry does.
REMOTE_MODULE = "policies.remote"


class IsolationError(RuntimeError):
    """The policy process could not be started or probed (the message says why)."""


class IsolatedPolicyError(RuntimeError):
    """The isolated policy raised: the child's message, without its port (records stay alike)."""


class PolicyProcessError(RuntimeError):
    """The isolated policy's process died or dropped its connection mid-episode.

    Not an :class:`~comani.evaluation.errors.InfrastructureError`: that process runs nothing but
    the policy, so losing it is the policy's fault and fails the episode. Were it an error
    record, a policy could crash on purpose whenever an episode goes badly and have it replayed
    until it succeeds.
    """


# ------------------------------------------------------------------------------------------
# Which policies are isolated
# ------------------------------------------------------------------------------------------

def policy_target(spec: str) -> str | None:
    """The ``module:callable`` behind a policy name or import path (None: unknown), found the
    way the registry finds it, without importing anything."""
    from comani.policy_registry import POLICIES, read_entry_points

    if spec not in POLICIES and ":" not in spec:
        read_entry_points()
    if spec in POLICIES:
        return POLICIES[spec]
    return spec if ":" in spec else None


def is_own_policy(spec: str) -> bool:
    """Whether ``spec`` builds its policy from code CoMani ships (the built-in table, or an
    import path into ``comani`` / ``policies`` of this installation)."""
    target = policy_target(spec)
    if target is None:
        return True  # unknown: nothing to isolate; the registry names the valid choices
    package = target.partition(":")[0].split(".")[0]
    return package in OWN_PACKAGES and _package_dir(package) == _own_root() / package


def should_isolate(spec: str, mode: str) -> bool:
    """``--isolate``: ``yes`` and ``no`` as said; ``auto`` isolates what is not CoMani's own."""
    if mode not in ISOLATE_MODES:
        raise ValueError(f"unknown --isolate {mode!r}; choose one of: {', '.join(ISOLATE_MODES)}")
    if mode == "auto":
        return not is_own_policy(spec)
    return mode == "yes" and policy_target(spec) is not None


def _own_root() -> Path:
    import comani

    return Path(comani.__file__).resolve().parents[1]


def _package_dir(package: str) -> Path | None:
    """Where ``package`` would be imported from (a top-level lookup runs none of its code)."""
    found = importlib.util.find_spec(package)
    if found is None or not found.submodule_search_locations:
        return None
    return Path(next(iter(found.submodule_search_locations))).resolve()


# ------------------------------------------------------------------------------------------
# The evaluator's side
# ------------------------------------------------------------------------------------------

def _child_env() -> dict[str, str]:
    """The parent's environment, with its ``sys.path`` so the child imports what it would."""
    paths = [str(Path(p).resolve()) if p else os.getcwd() for p in sys.path]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(dict.fromkeys(paths))}


def _run_child(mode: str, request: Mapping[str, Any]) -> tuple[subprocess.Popen[bytes],
                                                                 dict[str, Any]]:
    """Start ``python -m comani.evaluation.isolation MODE REQUEST`` and read its one-line
    answer (JSON). Its stdout is that line only; anything the policy prints goes to stderr."""
    try:
        encoded = json.dumps(dict(request))
    except TypeError as exc:
        raise IsolationError(f"an isolated policy takes only JSON values as arguments ({exc}); "
                             "pass plain values, or isolate='no' for a policy you trust"
                             ) from None
    process = subprocess.Popen(
        [sys.executable, "-m", __name__, mode, encoded],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=_child_env())
    try:
        line = _read_line(process, STARTUP_TIMEOUT_S)
    except BaseException:
        _stop(process)
        raise
    if not line:
        code = process.wait()
        raise IsolationError(f"the policy process exited with code {code} before it answered "
                             "(its traceback is above)")
    try:
        answer = json.loads(line)
    except json.JSONDecodeError:
        _stop(process)
        raise IsolationError(f"the policy process answered {line[:80]!r}, not JSON") from None
    if "error" in answer:
        _stop(process)
        raise _reproduced_error(answer)
    return process, answer


def _reproduced_error(answer: Mapping[str, Any]) -> Exception:
    """The child's error as the evaluator raises it in-process: a bad name or point mode is the
    registry's own one-line error; anything else an :class:`IsolationError`."""
    from comani.policy_registry import UnknownPolicyError
    from comani.protocol import PointModeError

    kinds: dict[str, type[Exception]] = {"UnknownPolicyError": UnknownPolicyError,
                                         "PointModeError": PointModeError}
    kind, message = str(answer.get("error_type")), str(answer["error"])
    if kind in kinds:
        return kinds[kind](message)
    return IsolationError(f"{kind}: {message}")


def _read_line(process: subprocess.Popen[bytes], timeout_s: float) -> str:
    """The child's first stdout line ('' if it exits first), or IsolationError after
    ``timeout_s``."""
    assert process.stdout is not None
    deadline = time.monotonic() + timeout_s
    data = b""
    with selectors.DefaultSelector() as selector:
        selector.register(process.stdout, selectors.EVENT_READ)
        while not data.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0:
                raise IsolationError(f"the policy process did not start in {timeout_s:g} s")
            if not selector.select(left):
                continue
            chunk = os.read(process.stdout.fileno(), 65536)
            if not chunk:
                break
            data += chunk
    return data.decode(errors="replace").strip()


def _stop(process: subprocess.Popen[bytes]) -> int | None:
    """End the child: SIGTERM, then SIGKILL after :data:`STOP_GRACE_S`; its exit code."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    for pipe in (process.stdin, process.stdout):
        if pipe is not None:
            pipe.close()
    return process.returncode


def probe_policy(spec: str, *, variant: str | None, suite: str, policy_kwargs: Mapping[str, Any],
                 default_checkpoint: bool = True) -> tuple[Declarations, str | None]:
    """(what ``spec``'s factory declares, its default checkpoint or None), read in a child so
    that the evaluator never imports the policy's module."""
    process, answer = _run_child("probe", {"spec": spec, "variant": variant, "suite": suite,
                                           "policy_kwargs": dict(policy_kwargs),
                                           "default_checkpoint": default_checkpoint})
    _stop(process)
    from comani.protocol import Declarations

    declared = Declarations(str(answer["point_mode"]), tuple(answer["privileged"]))
    return declared, answer.get("default_checkpoint")


class PolicyProcess:
    """One child process serving one policy on a free loopback port."""

    def __init__(self, spec: str, *, checkpoint: str | None, variant: str | None,
                 policy_kwargs: Mapping[str, Any]) -> None:
        request = {"spec": spec, "checkpoint": checkpoint, "variant": variant,
                   "policy_kwargs": dict(policy_kwargs)}
        self._process, answer = _run_child("serve", request)
        self.url = f"ws://127.0.0.1:{int(answer['port'])}"
        self.point_mode = str(answer["point_mode"])

    @property
    def pid(self) -> int:
        return self._process.pid

    @property
    def exit_code(self) -> int | None:
        """None while it runs."""
        return self._process.poll()

    def stop(self) -> None:
        _stop(self._process)


def _remote_policy_class() -> type:
    from comani.evaluation.errors import InfrastructureError
    from comani.importing import load_target

    remote_policy = load_target(f"{REMOTE_MODULE}:RemotePolicy")
    remote_error = load_target(f"{REMOTE_MODULE}:RemotePolicyError")

    class IsolatedPolicy(remote_policy):  # type: ignore[misc, valid-type]
        """The client of a :class:`PolicyProcess`: a policy whose calls cross a process.

        The worker seeds the child before each episode (:meth:`seed_process`: its global RNGs
        and the policy's ``set_seed``, what the worker and the rollout do in-process), so it has
        no ``set_seed`` for the rollout to call. A lost child is the policy's fault
        (:class:`PolicyProcessError`). No reply timeout of its own: as in-process, only
        ``--policy-timeout`` bounds a call.
        """

        def __init__(self, process: PolicyProcess) -> None:
            self.process = process
            self.point_mode = process.point_mode
            self.process_lost = False
            super().__init__(process.url, timeout_s=None)  # type: ignore[arg-type]

        def seed_process(self, seed: int) -> None:
            self._request({"__comani__": "seed", "seed": int(seed)})

        def _request(self, message: Mapping[str, Any]) -> dict[str, Any]:
            try:
                return super()._request(message)
            except InfrastructureError:  # the connection (RemoteConnectionError)
                self.process_lost = True
                time.sleep(0.1)  # a dying child: give its exit code a moment to show
                code = self.process.exit_code
                how = ("dropped the connection" if code is None
                       else f"exited with code {code}")
                raise PolicyProcessError(f"the isolated policy's process {how}") from None
            except remote_error as exc:
                raise IsolatedPolicyError(str(exc).split(" failed: ", 1)[-1]) from None

        def close(self) -> None:
            try:
                super().close()
            finally:
                self.process.stop()

    return IsolatedPolicy


def start_isolated_policy(spec: str, *, checkpoint: str | None, variant: str | None,
                          policy_kwargs: Mapping[str, Any]) -> Any:
    """Start ``spec`` in its own process; return the connected client (close it to stop it)."""
    process = PolicyProcess(spec, checkpoint=checkpoint, variant=variant,
                            policy_kwargs=policy_kwargs)
    try:
        return _remote_policy_class()(process)
    except BaseException:
        process.stop()
        raise


# ------------------------------------------------------------------------------------------
# The child's side
# ------------------------------------------------------------------------------------------

class _ServedPolicy:
    """The policy as the child serves it: ``set_seed`` seeds the child's global RNGs as the
    worker does in-process, and ``sys.exit`` inside a call fails that call instead of ending
    the connection."""

    def __init__(self, policy: Any) -> None:
        self._policy = policy
        self.observation_keys = frozenset(getattr(policy, "observation_keys", ()))
        self.control = getattr(policy, "control", "absolute")

    def set_seed(self, seed: int) -> None:
        from comani.evaluation.seeding import seed_everything

        seed_everything(seed)
        if callable(getattr(self._policy, "set_seed", None)):
            self._call(self._policy.set_seed, seed)

    def reset(self, instruction: str, graph: Any) -> None:
        self._call(self._policy.reset, instruction, graph)

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        return self._call(self._policy.infer, obs)

    @staticmethod
    def _call(method: Any, *args: Any) -> Any:
        try:
            return method(*args)
        except SystemExit as exc:
            raise RuntimeError(f"the policy called sys.exit({exc.code!r})") from None


def _watch_parent() -> None:
    """Exit when the parent goes: its end of our stdin closes, or we are handed to another
    parent (a SIGKILLed evaluator must not leave servers behind)."""
    parent = os.getppid()

    def on_stdin_closed() -> None:
        with open(0, "rb", closefd=False) as stdin:
            while stdin.read(65536):
                pass
        os._exit(0)

    def on_reparented() -> None:
        while os.getppid() == parent:
            time.sleep(_PARENT_POLL_S)
        os._exit(0)

    for watch in (on_stdin_closed, on_reparented):
        threading.Thread(target=watch, daemon=True, name=f"comani-{watch.__name__}").start()


def _child_main(mode: str, request: Mapping[str, Any]) -> int:
    answer_fd = os.dup(1)
    os.dup2(2, 1)  # whatever the policy prints goes to stderr; stdout carries the answer only
    sys.stdout = sys.stderr
    _watch_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the evaluator's; it stops us
    with os.fdopen(answer_fd, "w") as answer_file:
        try:
            answer, server = _child_answer(mode, request)
        except (Exception, SystemExit) as exc:
            answer_file.write(json.dumps({"error": str(exc),
                                          "error_type": type(exc).__name__}) + "\n")
            return 1
        answer_file.write(json.dumps(answer) + "\n")
    if server is not None:
        server.serve_forever()
    return 0


def _child_answer(mode: str, request: Mapping[str, Any]) -> tuple[dict[str, Any], Any]:
    from comani.policy_registry import POLICIES, default_checkpoint, make_policy, resolve
    from comani.protocol import Policy, declarations, declared_point_mode

    spec, kwargs = str(request["spec"]), dict(request.get("policy_kwargs") or {})
    if mode == "probe":
        declared = declarations(resolve(spec, POLICIES, "policy"),
                                variant=request.get("variant"), **kwargs)
        found = (default_checkpoint(spec, request.get("variant"), suite=request["suite"],
                                    **kwargs) if request.get("default_checkpoint") else None)
        return ({"point_mode": declared.point_mode, "privileged": list(declared.privileged),
                 "default_checkpoint": found}, None)
    if mode != "serve":
        raise ValueError(f"unknown mode {mode!r}; use serve or probe")
    from comani.importing import load_target

    policy = make_policy(spec, checkpoint=request.get("checkpoint"),
                         variant=request.get("variant"), **kwargs)
    if not isinstance(policy, Policy):
        raise TypeError(f"{spec} built a {type(policy).__name__}, which is not a policy: it "
                        "needs observation_keys, reset(instruction, graph) and infer(obs)")
    server = load_target(f"{REMOTE_MODULE}:PolicyServer")(_ServedPolicy(policy),
                                                          host="127.0.0.1", port=0, name=spec)
    return {"port": server.port, "point_mode": declared_point_mode(policy)}, server


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(f"usage: python -m {__name__} serve|probe REQUEST_JSON", file=sys.stderr)
        return 2
    return _child_main(argv[0], json.loads(argv[1]))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))


__all__ = ["ISOLATE_MODES", "IsolatedPolicyError", "IsolationError", "PolicyProcess",
           "PolicyProcessError", "is_own_policy", "probe_policy", "should_isolate",
           "start_isolated_policy"]
