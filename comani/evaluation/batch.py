"""``--envs-per-worker N``: one worker steps N environments and asks the policy once per batch.

Each environment belongs to an :class:`~comani.evaluation.worker.EpisodeWorker` of its own
(env, replay, fault memory, outcome), which plays its episode stepwise
(:meth:`~comani.evaluation.worker.EpisodeWorker.play`): the episode runs until it needs an
action chunk and waits there. Once every busy environment waits, the batch is answered with one
``infer_batch`` call of the shared policy (comani.protocol.BatchPolicy), or, for a policy
without it, with one ``infer`` per environment, each by that environment's own policy instance.
An environment whose episode ended takes the next episode of the worker's queue at once (or
idles when none is left), so the N environments stay busy with episodes of any length, and each
outcome is handed on as its episode ends, for the runner to write before the next.

Records equal those of ``--envs-per-worker 1``: every episode runs the same rollout code, its
environment is reset from its initial state, its policy state is its environment's own, and
the global RNGs (``random``, NumPy, torch) are seeded per episode and swapped in, episode by
episode, whenever that episode's code or its per-environment policy calls run
(:class:`~comani.evaluation.seeding.RngState`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from functools import partial
from typing import Any

from comani.evaluation.errors import PolicyTimeoutError
from comani.evaluation.seeding import RngState
from comani.evaluation.stepwise import PolicyCall, Stepwise, is_stepwise
from comani.evaluation.worker import (
    EpisodeSpec,
    EpisodeWorker,
    EvaluationError,
    GuardedPolicy,
    WorkerConfig,
    build_policy,
    resolve_callable,
)
from comani.protocol import PolicyOutputError, batch_interface_problem

Outcome = dict[str, Any]
#: What a batch answers one waiting episode: (True, the output) or (False, the exception).
Answer = tuple[bool, Any]
#: The answer of a policy without ``infer_batch``: each env's own instance is asked.
OWN: Answer = (True, object())


def check_batchable(envs_per_worker: int, isolated: bool,
                    episode_fn: Callable[..., Any] | str, policy: str = "") -> None:
    """Refuse, in one line naming the fix, what a batched worker cannot do."""
    n = envs_per_worker
    if n < 1:
        raise EvaluationError(f"--envs-per-worker must be at least 1 (1: one environment per "
                              f"worker, as without the option), got {n}")
    if n == 1:
        return
    if isolated:
        raise EvaluationError(
            f"--envs-per-worker {n} batches the policy's calls inside the worker, so it cannot "
            f"run isolated (--isolate yes, or auto for a policy that is not CoMani's own: "
            f"{policy}); pass --isolate no for code you trust, or --envs-per-worker 1")
    function = resolve_callable(episode_fn)
    if not is_stepwise(function):
        name = getattr(function, "__qualname__", repr(function))
        raise EvaluationError(
            f"--envs-per-worker {n} needs an episode function written stepwise (a generator "
            f"of policy calls, like comani.evaluation.rollout:play_episode); {name} is a plain "
            "function: pass its stepwise form, or --envs-per-worker 1")


class _EnvView:
    """Environment ``index``'s view of the shared batched policy, as the ordinary protocol:
    ``reset`` is ``reset_env``, ``set_seed`` is ``set_seed_env`` (when it has one), ``infer`` a
    batch of one. Every call goes through the shared policy's guard, so a hung one (any env's)
    is seen once, there; the batched worker closes the policy itself, once."""

    def __init__(self, policy: Any, guard: GuardedPolicy, index: int) -> None:
        self._policy = policy
        self._guard = guard
        self.index = index
        self.observation_keys = frozenset(getattr(policy, "observation_keys", ()))

    def reset(self, instruction: str, graph: Any) -> None:
        self._guard.call("reset_env", self._policy.reset_env, self.index, instruction, graph)

    def infer(self, obs: Any) -> dict[str, Any]:
        return self._guard.call("infer_batch", self._policy.infer_batch, [obs], [self.index])[0]

    def close(self) -> None:
        """Nothing: the other environments' views still use the policy."""

    def __getattr__(self, name: str) -> Any:  # control, point_mode, ... of the shared policy
        if name == "set_seed":
            set_seed_env = getattr(self._policy, "set_seed_env", None)
            if not callable(set_seed_env):
                raise AttributeError(name)
            return partial(self._guard.call, "set_seed_env", set_seed_env, self.index)
        return getattr(self._policy, name)


@dataclass
class _Running:
    """An episode under way on environment ``env``, waiting at ``call`` (an ``infer``)."""

    env: int
    spec: EpisodeSpec
    episode: Stepwise[Outcome]
    rng: RngState | None = None
    call: PolicyCall | None = None


class BatchedWorker:
    """N environments, one process, one policy call per batch (see the module docstring)."""

    def __init__(self, config: WorkerConfig) -> None:
        check_batchable(config.envs_per_worker, config.isolated, config.episode_fn,
                        config.policy)
        self.config = config
        self.size = config.envs_per_worker
        self._slots: list[EpisodeWorker] = []
        #: The shared policy and its guard, when it has ``infer_batch`` (else: one per env).
        self._shared: Any = None
        self._shared_guard: GuardedPolicy | None = None
        self._batched = False  # whether the policy has infer_batch (set up by setup)

    def setup(self) -> None:
        """Build the policy (or, without ``infer_batch``, one per env) and the N envs now."""
        if not self._slots:
            policy = build_policy(self.config)
            self._batched = callable(getattr(policy, "infer_batch", None))
            if self._batched:
                problem = batch_interface_problem(policy)
                if problem:
                    raise EvaluationError(
                        f"policy {self.config.policy!r} {problem}; add it (comani.protocol."
                        "BatchPolicy) or run with --envs-per-worker 1")
                self._share(policy)
                # the shared guard times every call (views call through it), not each env's
                untimed = replace(self.config, policy_timeout_s=None)
                self._slots = [EpisodeWorker(untimed, partial(self._view, env))
                               for env in range(self.size)]
            else:
                built = [policy]  # the first env's; the others build their own

                def first_then_fresh() -> Any:
                    return built.pop() if built else build_policy(self.config)

                self._slots = [EpisodeWorker(self.config, first_then_fresh if env == 0 else None)
                               for env in range(self.size)]
        for slot in self._slots:
            slot.setup()

    def _share(self, policy: Any) -> None:
        self._shared = policy
        self._shared_guard = GuardedPolicy(policy, self.config.policy_timeout_s)

    def _view(self, env: int) -> _EnvView:
        if self._shared is None:  # given up after a hung call: one fresh policy for all envs
            self._share(build_policy(self.config))
        assert self._shared_guard is not None
        return _EnvView(self._shared, self._shared_guard, env)

    def run_many(self, specs: Iterable[EpisodeSpec]) -> Iterator[tuple[EpisodeSpec, Outcome]]:
        """Play ``specs`` on the N envs; yield each ``(spec, outcome)`` as its episode ends."""
        self.setup()
        queue = iter(specs)
        running: dict[int, _Running] = {}
        try:
            while True:
                for env in range(self.size):  # a free env takes the next episode
                    while env not in running and not self._hung():
                        spec = next(queue, None)
                        if spec is None:
                            break
                        started = _Running(env, spec, self._slots[env].play(spec))
                        outcome = self._advance(started, None)
                        if outcome is None:
                            running[env] = started
                        else:  # it ended before its first infer (a reset that raised)
                            yield spec, outcome
                if self._hung():
                    for env in sorted(running):
                        yield from self._abandon(running.pop(env))
                    self._give_up_shared()
                    continue
                if not running:
                    return
                waiting = [running[env] for env in sorted(running)]
                # without infer_batch each env asks its own policy, in its own RNG state
                answers = self._answer(waiting) if self._batched else [OWN] * len(waiting)
                for episode, answer in zip(waiting, answers, strict=True):
                    outcome = self._advance(episode, answer)
                    if outcome is not None:
                        del running[episode.env]
                        yield episode.spec, outcome
        finally:
            for episode in running.values():
                episode.episode.close()

    def _advance(self, episode: _Running, answer: Answer | None) -> Outcome | None:
        """Run ``episode`` (in its own RNG state) to its next ``infer`` call (None) or its end
        (its outcome). ``answer``: what its pending call returned or raised; :data:`OWN`: ask
        its env's own policy first, in that state; None: the episode has not begun."""
        if episode.rng is not None:
            episode.rng.restore()
        if answer is OWN:
            assert episode.call is not None
            try:
                answer = (True, episode.call.answer_with(self._slots[episode.env].player))
            except Exception as exc:  # thrown into its episode, as a direct call's
                answer = (False, exc)
        try:
            if answer is None:
                episode.call = next(episode.episode)
            elif answer[0]:
                episode.call = episode.episode.send(answer[1])
            else:
                episode.call = episode.episode.throw(answer[1])
        except StopIteration as stop:
            return stop.value
        episode.rng = RngState.capture()
        return None

    def _answer(self, waiting: Sequence[_Running]) -> list[Answer]:
        """The batch's answers from one ``infer_batch`` of the shared policy."""
        guard = self._shared_guard
        assert guard is not None
        observations = [episode.call.args[0] for episode in waiting]  # type: ignore[union-attr]
        envs = [episode.env for episode in waiting]
        try:
            outputs = guard.call("infer_batch", self._shared.infer_batch, observations, envs)
            if not isinstance(outputs, Sequence) or len(outputs) != len(waiting):
                count = len(outputs) if isinstance(outputs, Sequence) else type(outputs).__name__
                raise PolicyOutputError(f"infer_batch answered {count} outputs for "
                                        f"{len(waiting)} observations")
        except Exception as exc:  # every episode of the batch gets it, as each would alone
            fault = exc if exc is guard.last_fault else None  # the policy's own, not a timeout
            for episode in waiting:
                self._slots[episode.env].note_fault(fault)
            return [(False, exc)] * len(waiting)
        return [(True, output) for output in outputs]

    def _hung(self) -> bool:
        """Whether a call to the shared policy ran past ``--policy-timeout``: the call cannot be
        stopped, so the policy may still change under the episodes that use it. (Each env's
        own policy, without ``infer_batch``, is replaced by its EpisodeWorker.)"""
        return self._shared_guard is not None and self._shared_guard.timed_out

    def _abandon(self, episode: _Running) -> Iterator[tuple[EpisodeSpec, Outcome]]:
        """End an episode whose policy state is lost with the shared policy: an error record,
        which a rerun plays again."""
        timeout = self.config.policy_timeout_s
        for _ in range(3):
            outcome = self._advance(episode, (False, PolicyTimeoutError(
                f"another environment's call to the batched policy took longer than "
                f"{timeout:g} s (--policy-timeout), so the policy was replaced")))
            if outcome is not None:
                yield episode.spec, outcome
                return
        raise EvaluationError(f"the episode function {self.config.episode_fn!r} goes on after "
                              "its policy timed out; it must let PolicyTimeoutError end it")

    def _give_up_shared(self) -> None:
        for slot in self._slots:
            slot.drop_policy()
        if self._shared_guard is not None:
            self._shared_guard.close()
        self._shared = self._shared_guard = None

    def close(self) -> None:
        """Close every env, then the policy (or the per-env policies)."""
        for slot in self._slots:
            slot.close()
        if self._shared_guard is not None:
            self._shared_guard.close()
        self._shared = self._shared_guard = None
