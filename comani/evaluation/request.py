"""What one ``comani evaluate`` asks for: one frozen request, checked once, passed down whole.

The CLI (and :func:`comani.evaluation.runner.evaluate`, its keyword convenience) builds an
:class:`EvaluationRequest`; the run's identity (:class:`~comani.evaluation.records.RunConfig`,
written to run.json) and each worker's :class:`~comani.evaluation.worker.WorkerConfig` are
derived from it, so an option is declared once instead of in four argument lists.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from comani.evaluation.batch import check_batchable
from comani.evaluation.isolation import ISOLATE_MODES, IsolationError, probe_policy, should_isolate
from comani.evaluation.records import RunConfig, portable_path, sha256_of
from comani.evaluation.rollout import Switch
from comani.evaluation.worker import (
    DEFAULT_ENV_FACTORY,
    DEFAULT_EPISODE_FN,
    DEFAULT_STEPWISE_EPISODE_FN,
    EvaluationError,
    WorkerConfig,
)
from comani.importing import target_name
from comani.protocol import declarations
from comani.sim.dynamics import SIM_VERSION
from comani.sim.perception_spec import PERCEPTION_VERSION, parse_perception
from comani.sim.scene_sets import SceneFileError, load_scene_set
from comani.tasks import Suite, Task, parse_task_list

#: Trials per task in the paper (Sec. V): 30 per atomic task, 20 per sequence.
DEFAULT_TRIALS = {Suite.MOD: 30, Suite.ACT: 30, Suite.SEQ: 20}
SWITCHES = tuple(mode.value for mode in Switch)
RECORD_MODES = ("none", "failures", "all")


def default_trials(suite: Suite | str) -> int:
    return DEFAULT_TRIALS[Suite.parse(suite)]


def default_out_dir(policy: str, suite: Suite | str, variant: str | None = None) -> Path:
    """``runs/<policy>[-<variant>]-<suite>``, with import paths made file-name safe."""
    name = "-".join(part for part in (policy, variant, Suite.parse(suite).value) if part)
    return Path("runs") / re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


@dataclass(frozen=True)
class EvaluationRequest:
    """Every option of an evaluation, as the user gave it (None: the protocol's default).

    Construction checks the options that need nothing but their own value (one line each,
    naming the option); :meth:`run_config` checks what needs the registries and the disk (the
    policy name, the tasks, the checkpoint). ``env_factory`` and ``episode_fn`` (callables or
    ``"module:function"``) default to the simulator and the real rollout; tests inject fakes.
    """

    policy: str
    suite: str
    tasks: str | None = None
    trials: int | None = None
    switch: str = "es"
    workers: int = 1
    backend: str = "local"
    ray_address: str | None = None
    out_dir: str | Path | None = None
    checkpoint: str | None = None
    variant: str | None = None
    record: str = "none"
    seed: int = 0
    max_steps: int | None = None
    image_size: int = 128
    policy_kwargs: Mapping[str, Any] = field(default_factory=dict)
    env_factory: Callable[..., Any] | str | None = None
    episode_fn: Callable[..., Any] | str | None = None
    #: Evaluate OOD tasks the checkpoint was trained on (records then name the overlap).
    allow_leakage: bool = False
    #: Evaluate a model whose training points another perception version made (records say so).
    allow_perception_mismatch: bool = False
    #: The torch device the policies were asked to use (``--device``, resolved), recorded in
    #: run.json and every record; None when the caller did not choose (the policy's default).
    device: str | None = None
    #: Seconds one ``reset``/``infer`` may take (None: no limit).
    policy_timeout: float | None = None
    #: A ``--perception`` spec (comani.sim.perception_spec), part of the run's identity.
    perception: str | None = None
    #: ``--isolate``: run the policy in a process of its own (auto: unless it is CoMani's own).
    #: Not part of the identity: it changes where the policy runs, never a result.
    isolate: str = "auto"
    #: ``--envs-per-worker``: environments each worker steps, one policy call per batch
    #: (comani.evaluation.batch). Not part of the identity: the records are the same.
    envs_per_worker: int = 1

    def __post_init__(self) -> None:
        if self.image_size < 1:
            raise EvaluationError(f"--image-size must be at least 1 pixel, got {self.image_size}")
        if self.policy_timeout is not None and not self.policy_timeout > 0:
            raise EvaluationError(f"--policy-timeout must be a positive number of seconds, got "
                                  f"{self.policy_timeout}")
        if self.trials is not None and self.trials < 1:
            raise EvaluationError(f"--trials must be at least 1, got {self.trials}")
        if self.max_steps is not None and self.max_steps < 1:
            raise EvaluationError(f"--max-steps must be at least 1, got {self.max_steps}")
        if self.switch not in SWITCHES:
            raise EvaluationError(f"unknown switch {self.switch!r}; choose one of: "
                                  f"{', '.join(SWITCHES)}")
        if self.record not in RECORD_MODES:
            raise EvaluationError(f"unknown record mode {self.record!r}; choose one of: "
                                  f"{', '.join(RECORD_MODES)}")
        if self.isolate not in ISOLATE_MODES:
            raise EvaluationError(f"unknown --isolate {self.isolate!r}; choose one of: "
                                  f"{', '.join(ISOLATE_MODES)}")
        if self.envs_per_worker != 1:  # what a batched worker cannot do, named now
            check_batchable(self.envs_per_worker, self.isolated,
                            self.episode_fn or DEFAULT_STEPWISE_EPISODE_FN, self.policy)
        object.__setattr__(self, "policy_kwargs", dict(self.policy_kwargs or {}))

    @property
    def isolated(self) -> bool:
        """Whether each worker runs the policy in a child process (``--isolate``)."""
        return should_isolate(self.policy, self.isolate)

    def perception_name(self, checkpoint: str | None = None) -> str:
        """The canonical name of the ``--perception`` setting (a bad one fails here); when none
        was given, the one ``checkpoint``'s training points were perceived with (the default
        when it does not say)."""
        from comani.provenance import training_perception

        spec = self.perception if self.perception is not None else training_perception(checkpoint)
        return parse_perception(spec).name

    @property
    def uses_simulator(self) -> bool:
        """No injected env: the simulator, whose scene files bound the number of trials."""
        return self.env_factory is None

    def run_dir(self) -> Path:
        """The run directory, absolute (default ``runs/<policy>[-<variant>]-<suite>``)."""
        out = (Path(self.out_dir) if self.out_dir else
               default_out_dir(self.policy, self.suite, self.variant))
        return out.resolve()

    def run_config(self) -> tuple[RunConfig, tuple[Task, ...], str | None]:
        """The run's identity, its tasks and the checkpoint path to load.

        Checks what the user typed against the registries and the disk (one clear error each)
        before anything is started. The config stores the checkpoint relative to the checkout,
        with its content hash.
        """
        from comani.policy_registry import POLICIES, default_checkpoint, resolve

        suite = Suite.parse(self.suite)
        chosen = parse_task_list(self.tasks, suite)
        if not chosen:
            raise EvaluationError(f"--tasks {self.tasks!r} selects no {suite.title} task")
        trials = default_trials(suite) if self.trials is None else self.trials
        checkpoint = self.checkpoint
        if self.isolated:  # its module is imported by a child only, never by the evaluator
            try:
                declared, found = probe_policy(
                    self.policy, variant=self.variant, suite=suite.value,
                    policy_kwargs=self.policy_kwargs, default_checkpoint=checkpoint is None)
            except IsolationError as exc:
                raise EvaluationError(f"could not read policy {self.policy!r}: {exc}") from None
        else:
            # unknown names fail here, listing the valid; the factory declares the point mode
            # and any privileged keys
            declared = declarations(resolve(self.policy, POLICIES, "policy"),
                                    variant=self.variant, **self.policy_kwargs)
            found = None
            if checkpoint is None:
                found = default_checkpoint(self.policy, self.variant, suite=suite.value,
                                           **self.policy_kwargs)
        if checkpoint is None:  # record the weights the policy will load on its own
            checkpoint = found
        stored, sha = checkpoint, None
        if checkpoint is not None and Path(checkpoint).exists():
            checkpoint = str(Path(checkpoint).resolve())
            stored, sha = portable_path(checkpoint), sha256_of(checkpoint)
        try:  # which initial states "trial k" means (identity: a regenerated file is not this run)
            scenes = load_scene_set(suite).digest()
        except SceneFileError as exc:
            raise EvaluationError(str(exc)) from None
        config = RunConfig(
            policy=self.policy, suite=suite.value,
            tasks=tuple(t.paper_index.value for t in chosen),
            task_code_ids=tuple(t.code_id.value for t in chosen),
            trials=trials, switch=self.switch, seed=self.seed, checkpoint=stored,
            checkpoint_sha256=sha, variant=self.variant, record=self.record,
            max_steps=self.max_steps, image_size=self.image_size,
            policy_kwargs=dict(self.policy_kwargs), perception=self.perception_name(checkpoint),
            point_mode=declared.point_mode, privileged=declared.privileged, device=self.device,
            scenes=scenes,
            env_factory=injected(self.env_factory),
            sim_version=SIM_VERSION, perception_version=PERCEPTION_VERSION)
        return config, chosen, checkpoint

    def worker_config(self, config: RunConfig, checkpoint: str | None, out: Path
                      ) -> WorkerConfig:
        """How each worker builds its policy and env for this run (``config`` and ``checkpoint``
        from :meth:`run_config`, ``out`` from :meth:`run_dir`)."""
        return WorkerConfig(
            policy=self.policy, suite=config.suite, out_dir=str(out), checkpoint=checkpoint,
            checkpoint_sha256=config.checkpoint_sha256, variant=self.variant,
            policy_kwargs=dict(config.policy_kwargs), record=self.record,
            max_steps=self.max_steps, seed=self.seed, image_size=self.image_size,
            env_factory=self.env_factory or DEFAULT_ENV_FACTORY,
            episode_fn=self.episode_fn or (DEFAULT_EPISODE_FN if self.envs_per_worker == 1
                                           else DEFAULT_STEPWISE_EPISODE_FN),
            policy_timeout_s=self.policy_timeout, perception=config.perception,
            point_mode=config.point_mode, privileged=config.privileged, isolated=self.isolated,
            envs_per_worker=self.envs_per_worker)


def injected(env_factory: Callable[..., Any] | str | None) -> str | None:
    """The ``module:name`` of a user's env factory; None for none or CoMani's simulator."""
    name = None if env_factory is None else target_name(env_factory)
    return None if name == DEFAULT_ENV_FACTORY else name
