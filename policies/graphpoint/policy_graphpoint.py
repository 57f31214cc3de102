"""GraphPoint in closed loop: the :class:`~comani.protocol.Policy` that runs a trained
:class:`~policies.graphpoint.modeling_graphpoint.GraphPointModel` (history, TorchScript freezing
of the encoder and the flow integration, action decoding). The network itself lives in
``modeling_graphpoint``; this module is what ``comani evaluate`` calls.
"""

from __future__ import annotations

import copy
import warnings
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from comani.sim.rotations import quat_to_matrix
from comani.tasks.registry import Subtask
from policies.graphpoint.modeling_graphpoint import (
    N_KEYPOINTS,
    GraphPointModel,
    delta_to_action,
    keypoints_to_action,
)


class _EncodeGraph(nn.Module):
    """:meth:`GraphPointModel.encode` on plain tensors, so TorchScript can trace and freeze it."""

    def __init__(self, model: GraphPointModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, actor: torch.Tensor, patient: torch.Tensor, target: torch.Tensor,
                lang: torch.Tensor, has_target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model.encode({"actor": actor, "patient": patient, "target": target}, lang,
                                 has_target)


class _IntegrateGraph(nn.Module):
    """:meth:`GraphPointModel.integrate` as a module's forward, for tracing."""

    def __init__(self, model: GraphPointModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, z: torch.Tensor, history: torch.Tensor, memory: torch.Tensor,
                memory_ok: torch.Tensor, lang: torch.Tensor) -> torch.Tensor:
        return self.model.integrate(z, history, memory, memory_ok, lang)


def freeze_graph(module: nn.Module, example: tuple[torch.Tensor, ...]) -> torch.jit.ScriptModule:
    """Trace ``module`` on ``example`` inputs, fold its weights in and let TorchScript fuse
    and pre-pack them (``optimize_for_inference``). Valid for inputs of the example's shapes;
    at batch size 1 this removes most of eager PyTorch's per-operation overhead.

    TorchScript is deprecated in favour of ``torch.compile``, which was measured here to compile
    for over a minute per process and run no faster on this CPU; torch is pinned, and
    ``freeze=False`` keeps the eager path. The tracer's warnings are about Python ints taken
    from shapes, which the per-shape cache in :class:`GraphPointPolicy` makes safe."""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        traced = torch.jit.trace(module.eval(), example, check_trace=False)
        return torch.jit.optimize_for_inference(torch.jit.freeze(traced))


@dataclass
class _EnvState:
    """What the policy remembers of one environment's episode (``comani.protocol``'s batched
    interface keeps one per environment index; the plain interface uses env 0)."""

    seed: int
    frames: deque[dict[str, np.ndarray]]
    generator: torch.Generator = field(init=False)
    task: dict[str, list[Any]] | None = None
    lang: torch.Tensor | None = None
    start_reference: torch.Tensor | None = None

    def __post_init__(self) -> None:
        self.generator = torch.Generator().manual_seed(self.seed)


class GraphPointPolicy:
    """Runs a :class:`GraphPointModel` in closed loop: keeps its own ``n_obs_steps``-frame history
    (padded with the first frame after a reset, as training windows are clamped at frame 0)
    and returns ``{"actions": (H, 7), "progress": float}`` per call.

    One history frame is kept per call, so calls must be ``config.obs_stride`` control steps
    apart (the evaluator's default of executing the whole chunk) to match the training windows.

    Batched (``comani evaluate --envs-per-worker N``; comani.protocol.BatchPolicy): one state
    (history, language, start reference, flow-noise generator) per environment, and
    :meth:`infer_batch` stacks the waiting environments' windows into one encoder pass and one
    flow integration. Each environment draws its own noise, so its answers are those of
    :meth:`infer` for that environment alone, up to float rounding of the batched kernels.
    """

    def __init__(self, model: GraphPointModel, seed: int = 0,
                 encoder_dtype: torch.dtype = torch.float32, freeze: bool = True) -> None:
        self.model = model.eval()
        self.seed = seed
        # Optional low-precision copy for the encoder only: its matrices are large enough for
        # bfloat16 matrix units to pay off, while the flow decoder stays in float32.
        self._encoder = model if encoder_dtype == torch.float32 else (
            copy.deepcopy(model).to(encoder_dtype).eval())
        #: Trace-and-freeze the encoder and the flow integration on the first call with each
        #: input shape (batch size included); same outputs up to float rounding, far less
        #: per-operation overhead.
        self.freeze = freeze
        self._frozen: dict[tuple[Any, ...], torch.jit.ScriptModule] = {}
        self._encode_graph = _EncodeGraph(self._encoder)
        self._integrate_graph = _IntegrateGraph(model)
        self.observation_keys = frozenset({"actor_points", "patient_points", "target_points",
                                           "cam_extrinsics"})
        self._envs: dict[int, _EnvState] = {}

    @property
    def device(self) -> torch.device:
        return self.model.frame_embed.device

    @property
    def _frames(self) -> deque[dict[str, np.ndarray]]:
        """Environment 0's history (the plain interface's)."""
        return self._env(0).frames

    def _env(self, env: int) -> _EnvState:
        if env not in self._envs:
            self._envs[env] = _EnvState(self.seed, deque(maxlen=self.model.config.n_obs_steps))
        return self._envs[env]

    def set_seed(self, seed: int) -> None:
        """Seed the flow noise (the evaluator calls this per episode; reset() re-applies it)."""
        self.set_seed_env(0, seed)

    def set_seed_env(self, env: int, seed: int) -> None:
        """:meth:`set_seed` for environment ``env`` of a batch."""
        state = self._env(env)
        state.seed = seed
        state.generator = torch.Generator().manual_seed(seed)

    def reset(self, instruction: str, graph: Subtask) -> None:
        self.reset_env(0, instruction, graph)

    def reset_env(self, env: int, instruction: str, graph: Subtask) -> None:
        """:meth:`reset` for environment ``env`` of a batch."""
        state = self._env(env)
        state.task = {"action": [graph.action.value], "modifier": [graph.modifier.value],
                      "instruction": [graph.instruction or instruction],
                      "has_target": [graph.target is not None]}
        with torch.no_grad():
            state.lang = self.model.language_condition(state.task)
        state.frames.clear()
        state.start_reference = None
        state.generator = torch.Generator().manual_seed(state.seed)

    def _window(self, states: Sequence[_EnvState]) -> dict[str, torch.Tensor]:
        """The environments' history windows, stacked: (B, T, ...) per observation key."""
        windows = []
        for state in states:
            frames = state.frames
            windows.append([frames[0]] * (frames.maxlen - len(frames)) + list(frames))
        return {k: torch.as_tensor(np.stack([np.stack([f[k] for f in w]) for w in windows]),
                                   device=self.device)
                for k in windows[0][0]}

    def _encode(self, geo: Mapping[str, torch.Tensor], lang: torch.Tensor,
                has_target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Memory and its mask, computed in the encoder's precision, returned in float32."""
        dtype = self._encoder.frame_embed.dtype
        args = (*(geo[k].to(dtype) for k in ("actor", "patient", "target")), lang.to(dtype),
                has_target)
        memory, memory_ok = self._run(self._encode_graph, args)
        return memory.to(lang.dtype), memory_ok

    def _sample(self, states: Sequence[_EnvState], history: torch.Tensor, memory: torch.Tensor,
                memory_ok: torch.Tensor, lang: torch.Tensor) -> torch.Tensor:
        """Integrate the flow from each environment's own noise (its generator, its seed)."""
        z = torch.cat([self.model.noise(1, state.generator) for state in states])
        return self._run(self._integrate_graph, (z.to(history.device), history, memory,
                                                 memory_ok, lang))

    def _run(self, graph: nn.Module, args: tuple[torch.Tensor, ...]) -> Any:
        """``graph(*args)``: eagerly, or through its frozen trace for these input shapes."""
        if not self.freeze:
            return graph(*args)
        key = (type(graph).__name__, *(tuple(a.shape) for a in args))
        if key not in self._frozen:
            self._frozen[key] = freeze_graph(graph, args)
        return self._frozen[key](*args)

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        return self.infer_batch([obs], [0])[0]

    @torch.inference_mode()
    def infer_batch(self, observations: Sequence[Mapping[str, Any]], envs: Sequence[int]
                    ) -> list[dict[str, Any]]:
        """One chunk per observation (``observations[i]`` from environment ``envs[i]``), from one
        encoder pass and one flow integration over the stacked windows."""
        states = [self._env(env) for env in envs]
        if any(state.task is None or state.lang is None for state in states):
            raise RuntimeError("call reset(instruction, graph) before infer()")
        model, cfg = self.model, self.model.config
        keys = ["actor_points", "patient_points", "target_points"]
        keys += ["eef_pos", "eef_quat"] if cfg.output == "delta" else []
        for obs in observations:
            missing = [k for k in [*keys, "cam_extrinsics"] if k not in obs]
            if missing:
                raise KeyError(f"GraphPoint needs observation keys {missing}; the evaluator "
                               "must provide policy.observation_keys")
        for state, obs in zip(states, observations, strict=True):
            state.frames.append({k: np.asarray(obs[k], dtype=np.float32) for k in keys})
        flags = [bool(state.task["has_target"][0]) for state in states]  # type: ignore[index]
        has_target = torch.tensor(flags, device=self.device)
        lang = torch.cat([state.lang for state in states])  # type: ignore[misc]
        geo = model.geometry(self._window(states))
        normed = model.normalize_points(geo)
        memory, memory_ok = self._encode(normed, lang, has_target)
        patient = model.patient_summary(memory)
        for i, state in enumerate(states):
            if state.start_reference is None:  # first call after reset = the subtask's start
                state.start_reference = patient[i:i + 1]
        targets = model.target_summary(memory)
        reference = torch.cat([targets[i:i + 1] if flag else state.start_reference
                               for i, (flag, state) in enumerate(zip(flags, states, strict=True))])
        progress = torch.sigmoid(model.progress(patient, reference, lang))
        z = self._sample(states, normed["actor"].flatten(2), memory, memory_ok, lang)
        if "target" in model.normalizer:
            z = model.normalizer.unnormalize("target", z)
        trajectories = z.cpu().numpy().astype(np.float64)
        tcp = geo["tcp"].cpu().numpy()
        return [{"actions": self._actions(trajectories[i], tcp[i], obs),
                 "progress": float(progress[i])} for i, obs in enumerate(observations)]

    def _actions(self, trajectory: np.ndarray, tcp: np.ndarray, obs: Mapping[str, Any]
                 ) -> np.ndarray:
        """One environment's (H, 7) absolute actions from its decoded trajectory."""
        if self.model.config.output == "delta":
            return delta_to_action(trajectory, np.asarray(obs["eef_pos"], float),
                                   quat_to_matrix(np.asarray(obs["eef_quat"], float)))
        keypoints = trajectory[:, :18].reshape(-1, N_KEYPOINTS, 3) + tcp
        return keypoints_to_action(keypoints, trajectory[:, 18],
                                   np.asarray(obs["cam_extrinsics"], float))
