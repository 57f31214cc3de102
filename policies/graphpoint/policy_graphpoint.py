"""GraphPoint in closed loop: the :class:`~comani.protocol.Policy` that runs a trained
:class:`~policies.graphpoint.modeling_graphpoint.GraphPointModel` (history, TorchScript freezing
of the encoder and the flow integration, action decoding). The network itself lives in
``modeling_graphpoint``; this module is what ``comani evaluate`` calls.
"""

from __future__ import annotations

import copy
import warnings
from collections import deque
from collections.abc import Mapping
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


class GraphPointPolicy:
    """Runs a :class:`GraphPointModel` in closed loop: keeps its own ``n_obs_steps``-frame history
    (padded with the first frame after a reset, as training windows are clamped at frame 0)
    and returns ``{"actions": (H, 7), "progress": float}`` per call.

    One history frame is kept per call, so calls must be ``config.obs_stride`` control steps
    apart (the evaluator's default of executing the whole chunk) to match the training windows.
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
        #: input shape; same outputs up to float rounding, far less per-operation overhead.
        self.freeze = freeze
        self._frozen: dict[tuple[Any, ...], torch.jit.ScriptModule] = {}
        self._encode_graph = _EncodeGraph(self._encoder)
        self._integrate_graph = _IntegrateGraph(model)
        cfg = model.config
        self.observation_keys = frozenset({"actor_points", "patient_points", "target_points",
                                           "cam_extrinsics"})
        self._frames: deque[dict[str, np.ndarray]] = deque(maxlen=cfg.n_obs_steps)
        self._task: dict[str, list[Any]] | None = None
        self._lang: torch.Tensor | None = None
        self._start_reference: torch.Tensor | None = None
        self._generator = torch.Generator().manual_seed(seed)

    @property
    def device(self) -> torch.device:
        return self.model.frame_embed.device

    def set_seed(self, seed: int) -> None:
        """Seed the flow noise (the evaluator calls this per episode; reset() re-applies it)."""
        self.seed = seed
        self._generator = torch.Generator().manual_seed(seed)

    def reset(self, instruction: str, graph: Subtask) -> None:
        self._task = {"action": [graph.action.value], "modifier": [graph.modifier.value],
                      "instruction": [graph.instruction or instruction],
                      "has_target": [graph.target is not None]}
        with torch.no_grad():
            self._lang = self.model.language_condition(self._task)
        self._frames.clear()
        self._start_reference = None
        self._generator = torch.Generator().manual_seed(self.seed)

    def _window(self) -> dict[str, torch.Tensor]:
        frames = [self._frames[0]] * (self._frames.maxlen - len(self._frames)) + list(self._frames)
        return {k: torch.as_tensor(np.stack([f[k] for f in frames]), device=self.device)[None]
                for k in frames[0]}

    def _encode(self, geo: Mapping[str, torch.Tensor], has_target: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Memory and its mask, computed in the encoder's precision, returned in float32."""
        assert self._lang is not None
        dtype = self._encoder.frame_embed.dtype
        args = (*(geo[k].to(dtype) for k in ("actor", "patient", "target")),
                self._lang.to(dtype), has_target)
        memory, memory_ok = self._run(self._encode_graph, args)
        return memory.to(self._lang.dtype), memory_ok

    def _sample(self, history: torch.Tensor, memory: torch.Tensor, memory_ok: torch.Tensor
                ) -> torch.Tensor:
        assert self._lang is not None
        z = self.model.noise(history.shape[0], self._generator).to(history.device)
        return self._run(self._integrate_graph, (z, history, memory, memory_ok, self._lang))

    def _run(self, graph: nn.Module, args: tuple[torch.Tensor, ...]) -> Any:
        """``graph(*args)``: eagerly, or through its frozen trace for these input shapes."""
        if not self.freeze:
            return graph(*args)
        key = (type(graph).__name__, *(tuple(a.shape) for a in args))
        if key not in self._frozen:
            self._frozen[key] = freeze_graph(graph, args)
        return self._frozen[key](*args)

    @torch.inference_mode()
    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        if self._task is None or self._lang is None:
            raise RuntimeError("call reset(instruction, graph) before infer()")
        model, cfg = self.model, self.model.config
        keys = ["actor_points", "patient_points", "target_points"]
        keys += ["eef_pos", "eef_quat"] if cfg.output == "delta" else []
        missing = [k for k in [*keys, "cam_extrinsics"] if k not in obs]
        if missing:
            raise KeyError(f"GraphPoint needs observation keys {missing}; the evaluator must "
                           "provide policy.observation_keys")
        self._frames.append({k: np.asarray(obs[k], dtype=np.float32) for k in keys})
        has_target = torch.tensor([self._task["has_target"][0]], device=self.device)
        geo = model.geometry(self._window())
        normed = model.normalize_points(geo)
        memory, memory_ok = self._encode(normed, has_target)
        patient = model.patient_summary(memory)
        if self._start_reference is None:  # first call after reset = the subtask's first frame
            self._start_reference = patient
        reference = model.target_summary(memory) if has_target[0] else self._start_reference
        progress = torch.sigmoid(model.progress(patient, reference, self._lang))
        z = self._sample(normed["actor"].flatten(2), memory, memory_ok)
        if "target" in model.normalizer:
            z = model.normalizer.unnormalize("target", z)
        trajectory = z[0].cpu().numpy().astype(np.float64)
        if cfg.output == "delta":
            actions = delta_to_action(trajectory, np.asarray(obs["eef_pos"], float),
                                      quat_to_matrix(np.asarray(obs["eef_quat"], float)))
        else:
            keypoints = trajectory[:, :18].reshape(-1, N_KEYPOINTS, 3)
            keypoints = keypoints + geo["tcp"][0].cpu().numpy()
            actions = keypoints_to_action(keypoints, trajectory[:, 18],
                                          np.asarray(obs["cam_extrinsics"], float))
        return {"actions": actions, "progress": float(progress[0])}
