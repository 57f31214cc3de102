"""Episodes as generators of policy calls, so one process can interleave several of them.

An episode function written *stepwise* (``rollout.play_episode``, ``fakes.play_episode``) never
calls its policy: it yields a :class:`PolicyCall` wherever it needs an answer and is sent the
answer back (or has the policy's exception thrown in at that point, so its own ``try`` blocks
treat it exactly as a direct call's). :func:`drive` answers every call with one policy, which is
what the plain ``run_episode`` does; ``comani.evaluation.batch`` instead collects the ``infer``
calls of N environments and answers them with one ``infer_batch``. Either way the episode runs
the same code, which is why a batched run's records equal an unbatched run's.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Any, TypeVar

T = TypeVar("T")

#: A stepwise episode: yields policy calls, is sent their answers, returns the episode's result.
Stepwise = Generator["PolicyCall", Any, T]


@dataclass(frozen=True)
class PolicyCall:
    """One request of an episode to its policy: ``policy.<method>(*args)``."""

    method: str  # "set_seed", "reset" or "infer"
    args: tuple[Any, ...]

    def answer_with(self, policy: Any) -> Any:
        return getattr(policy, self.method)(*self.args)


def relay(episode: Stepwise[T], policy: Any, passed: frozenset[str] = frozenset({"infer"})
          ) -> Stepwise[T]:
    """Answer ``episode``'s calls with ``policy``, except those named in ``passed``, which are
    yielded on to the caller (a batcher) and answered (or thrown into) by it."""
    try:
        call = next(episode)
        while True:
            if call.method in passed:
                try:
                    answer = yield call
                except Exception as exc:  # the caller's answer was the policy's exception
                    call = episode.throw(exc)
                    continue
            else:
                try:
                    answer = call.answer_with(policy)
                except BaseException as exc:  # as a direct call would raise it, there
                    call = episode.throw(exc)
                    continue
            call = episode.send(answer)
    except StopIteration as stop:
        return stop.value
    finally:
        episode.close()  # an abandoned episode still closes its recorder


def drive(episode: Stepwise[T], policy: Any) -> T:
    """Play a stepwise episode to its end, answering every call with ``policy``."""
    try:
        next(relay(episode, policy, passed=frozenset()))
    except StopIteration as stop:
        return stop.value
    raise AssertionError("relay with nothing passed on never yields")


def is_stepwise(function: Callable[..., Any]) -> bool:
    """Whether an episode function is written stepwise (a generator function)."""
    return inspect.isgeneratorfunction(inspect.unwrap(function))


def plain(function: Callable[..., Any]) -> Callable[..., Any]:
    """An episode function as the worker calls it, ``fn(env, policy, task, init, **kw) ->
    result``: a stepwise one is driven by the policy it is given, a plain one is itself."""
    if not is_stepwise(function):
        return function

    def run(env: Any, policy: Any, *args: Any, **kwargs: Any) -> Any:
        return drive(function(env, policy, *args, **kwargs), policy)

    return run
