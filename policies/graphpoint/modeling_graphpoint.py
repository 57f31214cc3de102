"""GraphPoint (paper Section III): a role-structured entity-graph encoder over TCP-relative
points, a conditional-flow decoder over future gripper keypoints, and a progress head.

Data flow of one sample (B = batch, T = n_obs_steps frames, N = points per entity, H = horizon)::

    actor (B,T,6,3) patient (B,T,N,3) target (B,T,N,3)      camera frame
      -> minus the current TCP (keypoint 5 of frame T-1)     TCP-relative, camera axes kept
      -> shared point MLP (+ keypoint identity for the actor), 4 CLS tokens per entity-frame
      -> enc_layers alternating Local (per entity-frame, AdaLN on e_r) and Global (CLS only,
         AdaLN on [l_act;l_mod], chain A<->P<->T at each time, within-role temporal links,
         A-T masked): 8 layers = 4 Local + 4 Global in the paper config
      -> memory M_t = current-frame CLS tokens (3 x n_cls)
    decoder: [actor history (T) ; noisy future (H)] tokens, AdaRMSNorm + gated residuals on
             [l_act;l_mod;tau], self-attention (history sees history only) + cross-attention to M_t
      -> velocity of (H, 19): 6 keypoints x xyz + gripper, integrated tau 1 -> 0 in 10 Euler steps
    progress: sigmoid(MLP([C_P ; C_T ; l])), C_T = the patient CLS of the subtask's first frame
              when the subtask has no target (rotate).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from comani.sim.rotations import matrix_to_rotvec, quat_to_matrix, rotvec_to_matrix
from policies.common.keypoint_actions import commanded_keypoints, keypoints_to_poses
from policies.common.language import EmbeddingCache
from policies.common.normalization import Normalizer
from policies.graphpoint.configuration_graphpoint import GraphPointConfig

ACTOR, PATIENT, TARGET = 0, 1, 2
N_KEYPOINTS = 6
TCP_KEYPOINT = 5
#: Chain edges of the global graph (both directions): actor-patient and patient-target.
CHAIN_EDGES = frozenset({(ACTOR, PATIENT), (PATIENT, ACTOR), (PATIENT, TARGET), (TARGET, PATIENT)})
#: Observation arrays GraphPoint reads from a dataset window.
OBS_KEYS = ("actor_points", "patient_points", "target_points", "eef_pos", "eef_quat",
            "cam_extrinsics")


# ------------------------------------------------------------------------------------------
# Attention masks
# ------------------------------------------------------------------------------------------

def global_attention_mask(n_roles: int, n_times: int, n_cls: int,
                          connectivity: str = "chain") -> torch.Tensor:
    """(L, L) bool, True = query may attend key, over CLS tokens ordered [role][time][cls].

    ``chain``: a role sees all of its own CLS tokens at every observed time (within-role
    temporal links) and, at the same time only, the roles adjacent in A<->P<->T; actor and
    target never see each other directly. ``full``: everything sees everything.
    """
    roles = torch.arange(n_roles).repeat_interleave(n_times * n_cls)
    times = torch.arange(n_times).repeat_interleave(n_cls).repeat(n_roles)
    if connectivity == "full" or n_roles == 1:
        return torch.ones(len(roles), len(roles), dtype=torch.bool)
    same_role = roles[:, None] == roles[None, :]
    same_time = times[:, None] == times[None, :]
    edge = torch.zeros(n_roles, n_roles, dtype=torch.bool)
    for a, b in CHAIN_EDGES:
        edge[a, b] = True
    return same_role | (same_time & edge[roles[:, None], roles[None, :]])


def mask_missing_target(mask: torch.Tensor, n_times: int, n_cls: int,
                        has_target: torch.Tensor) -> torch.Tensor:
    """(B, 1, L, L): no token outside the target role attends a target that does not exist
    (rotate); target tokens still see each other so no attention row is empty."""
    roles = torch.arange(mask.shape[0], device=mask.device) // (n_times * n_cls)
    key_is_target = (roles == TARGET)[None, :]
    query_is_target = (roles == TARGET)[:, None]
    blocked = key_is_target & ~query_is_target  # (L, L)
    missing = ~has_target.view(-1, 1, 1)
    return (mask[None] & ~(blocked[None] & missing)).unsqueeze(1)


def decoder_attention_mask(n_history: int, horizon: int) -> torch.Tensor:
    """(L, L) bool: history tokens attend history only, future tokens attend everything."""
    total = n_history + horizon
    mask = torch.ones(total, total, dtype=torch.bool)
    mask[:n_history, n_history:] = False
    return mask


# ------------------------------------------------------------------------------------------
# Geometry
# ------------------------------------------------------------------------------------------

def tcp_relative(points: torch.Tensor, tcp: torch.Tensor) -> torch.Tensor:
    """Subtract the current TCP (B, 3) from points of any shape (B, ..., 3); axes are kept."""
    return points - tcp.view(tcp.shape[0], *([1] * (points.dim() - 2)), 3)


def role_aware_point_collapse(patient: torch.Tensor, target: torch.Tensor, tcp: torch.Tensor,
                              collapse_patient: torch.Tensor, collapse_target: torch.Tensor,
                              nearest: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    """RPC: replace a collapsed patient set by the mean of its ``nearest`` points closest to the
    TCP and a collapsed target set by its centroid (per frame), so shape cannot be a shortcut.

    patient/target (B, T, N, 3), tcp (B, T, 3) per frame, flags (B,) bool.
    """
    distance = (patient - tcp[:, :, None]).norm(dim=-1)  # (B, T, N)
    k = min(nearest, patient.shape[2])
    idx = distance.topk(k, dim=-1, largest=False).indices
    near = torch.gather(patient, 2, idx[..., None].expand(-1, -1, -1, 3)).mean(2, keepdim=True)
    centroid = target.mean(2, keepdim=True)
    patient = torch.where(collapse_patient.view(-1, 1, 1, 1), near.expand_as(patient), patient)
    target = torch.where(collapse_target.view(-1, 1, 1, 1), centroid.expand_as(target), target)
    return patient, target


def keypoints_to_action(keypoints_cam: np.ndarray, gripper: np.ndarray,
                        cam_to_world: np.ndarray) -> np.ndarray:
    """(H, 6, 3) camera-frame keypoints + (H,) gripper -> (H, 7) absolute world actions, by
    Kabsch alignment of the reference keypoints (robot geometry) to each predicted set."""
    actions = np.empty((len(keypoints_cam), 7))
    actions[:, :6] = keypoints_to_poses(keypoints_cam[None], cam_to_world[None])[0]
    actions[:, 6] = np.clip(gripper, -1.0, 1.0)
    return actions


def delta_to_action(delta: np.ndarray, eef_pos: np.ndarray, eef_rot: np.ndarray) -> np.ndarray:
    """(H, 7) Cartesian deltas from the current TCP (world) -> (H, 7) absolute actions."""
    actions = np.empty((len(delta), 7))
    actions[:, :3] = eef_pos + delta[:, :3]
    for h in range(len(delta)):
        actions[h, 3:6] = matrix_to_rotvec(rotvec_to_matrix(delta[h, 3:6]) @ eef_rot)
    actions[:, 6] = np.clip(delta[:, 6], -1.0, 1.0)
    return actions


def delta_targets(actions: np.ndarray, eef_pos: np.ndarray, eef_quat: np.ndarray) -> np.ndarray:
    """(B, H, 7) absolute world actions -> deltas from the current TCP pose (B, 3), (B, 4)."""
    out = np.empty_like(actions)
    out[..., :3] = actions[..., :3] - eef_pos[:, None]
    out[..., 6] = actions[..., 6]
    for b, quat in enumerate(eef_quat):
        rot_now_inv = quat_to_matrix(quat).T
        for h, action in enumerate(actions[b]):
            out[b, h, 3:6] = matrix_to_rotvec(rotvec_to_matrix(action[3:6]) @ rot_now_inv)
    return out


# ------------------------------------------------------------------------------------------
# Building blocks
# ------------------------------------------------------------------------------------------

class Attention(nn.Module):
    """Multi-head (self or cross) attention with a boolean mask (True = may attend)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def keys_values(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-head keys and values of ``context`` (reusable while the context is fixed)."""
        b, n, _ = context.shape
        k, v = self.kv(context).view(b, n, 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None,
                mask: torch.Tensor | None = None,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        b, n, d = x.shape
        q = self.q(x).view(b, n, self.heads, -1).transpose(1, 2)
        k, v = kv if kv is not None else self.keys_values(x if context is None else context)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(b, n, d))


def feed_forward(dim: int, mult: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, dim * mult), nn.GELU(), nn.Linear(dim * mult, dim))


class AdaLN(nn.Module):
    """(1 + gamma(q)) * LN(h) + beta(q); zero-initialised so a block starts as plain LN."""

    def __init__(self, dim: int, cond_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.mod = nn.Linear(cond_dim, 2 * dim)
        nn.init.zeros_(self.mod.weight)
        nn.init.zeros_(self.mod.bias)

    def forward(self, h: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.mod(cond).unsqueeze(1).chunk(2, dim=-1)
        return (1 + gamma) * self.norm(h) + beta


class AdaRMSNorm(nn.Module):
    """(1 + gamma(q)) * RMS(h) + beta(q), plus a gate g(q) for the residual update it feeds."""

    def __init__(self, dim: int, cond_dim: int) -> None:
        super().__init__()
        self.norm = nn.RMSNorm(dim, elementwise_affine=False)
        self.mod = nn.Linear(cond_dim, 3 * dim)
        nn.init.zeros_(self.mod.weight)
        nn.init.zeros_(self.mod.bias)

    def modulation(self, cond: torch.Tensor) -> torch.Tensor:
        """(B, 1, 3 dim) [gamma; beta; gate] for condition ``cond`` (B, cond_dim)."""
        return self.mod(cond).unsqueeze(1)

    def forward(self, h: torch.Tensor, modulation: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        gamma, beta, gate = modulation.chunk(3, dim=-1)
        return (1 + gamma) * self.norm(h) + beta, gate


class EncoderBlock(nn.Module):
    """Pre-norm self-attention + feed-forward, both AdaLN-conditioned (Local and Global).

    ``rows`` keeps only those tokens' outputs: every token is still a key, but only the kept
    ones are queries and go through the feed-forward. The encoder's last Local and Global
    layers use it, because only the current-frame CLS tokens leave the encoder (the same
    result as slicing the full output, for a fraction of the work).
    """

    def __init__(self, dim: int, heads: int, cond_dim: int, ff_mult: int) -> None:
        super().__init__()
        self.norm_attn = AdaLN(dim, cond_dim)
        self.attn = Attention(dim, heads)
        self.norm_ff = AdaLN(dim, cond_dim)
        self.ff = feed_forward(dim, ff_mult)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, mask: torch.Tensor | None = None,
                rows: slice | torch.Tensor | None = None) -> torch.Tensor:
        h = self.norm_attn(x, cond)
        if rows is None:
            x = x + self.attn(h, mask=mask)
        else:
            if mask is not None and mask.shape[-2] > 1:
                mask = mask[..., rows, :]
            x = x[:, rows] + self.attn(h[:, rows], context=h, mask=mask)
        return x + self.ff(self.norm_ff(x, cond))


class DecoderBlock(nn.Module):
    """Self-attention over trajectory steps, cross-attention to the memory, feed-forward; each
    behind AdaRMSNorm with a gated residual.

    The conditioning (``modulations``) and the memory's keys and values (``memory_kv``) are
    separate calls because sampling reuses them: the memory is fixed for a whole policy call and
    the flow times are known in advance, so each is computed once per call, not once per Euler
    step (the decoder's small matrices make it bound by weight reads at batch size 1).
    """

    def __init__(self, dim: int, heads: int, cond_dim: int, ff_mult: int) -> None:
        super().__init__()
        self.norm_self = AdaRMSNorm(dim, cond_dim)
        self.self_attn = Attention(dim, heads)
        self.norm_cross = AdaRMSNorm(dim, cond_dim)
        self.cross_attn = Attention(dim, heads)
        self.norm_ff = AdaRMSNorm(dim, cond_dim)
        self.ff = feed_forward(dim, ff_mult)

    def modulations(self, cond: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(norm.modulation(cond)
                     for norm in (self.norm_self, self.norm_cross, self.norm_ff))

    def memory_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.cross_attn.keys_values(memory)

    def forward(self, x: torch.Tensor, memory_kv: tuple[torch.Tensor, torch.Tensor],
                modulations: tuple[torch.Tensor, ...], self_mask: torch.Tensor,
                memory_mask: torch.Tensor) -> torch.Tensor:
        mod_self, mod_cross, mod_ff = modulations
        h, gate = self.norm_self(x, mod_self)
        x = x + gate * self.self_attn(h, mask=self_mask)
        h, gate = self.norm_cross(x, mod_cross)
        x = x + gate * self.cross_attn(h, mask=memory_mask, kv=memory_kv)
        h, gate = self.norm_ff(x, mod_ff)
        return x + gate * self.ff(h)


def timestep_embedding(tau: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of the flow time tau in [0, 1] (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=tau.device) / half)
    angles = 1000.0 * tau[:, None] * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


# ------------------------------------------------------------------------------------------
# The model
# ------------------------------------------------------------------------------------------

class GraphPointModel(nn.Module):
    """Encoder + flow decoder + progress head; ``compute_loss`` for the shared training loop."""

    #: Bump when parameters change meaning, so old checkpoints are refused clearly.
    code_version = 2  # v2: trained on commanded (not observed) future keypoints

    def __init__(self, config: GraphPointConfig, language: EmbeddingCache,
                 normalizer: Normalizer | None = None) -> None:
        super().__init__()
        self.config = config
        self.language = language
        self.normalizer = normalizer or Normalizer()
        d, c = config.d_model, config.n_cls
        self.n_roles = 1 if config.merged_entities else 3
        lang_cond = 2 * d
        self.point_mlp = nn.Sequential(nn.Linear(3, d), nn.GELU(), nn.Linear(d, d))
        self.keypoint_embed = nn.Embedding(N_KEYPOINTS, d)
        self.role_embed = nn.Embedding(3, d)
        self.cls_tokens = nn.Parameter(torch.randn(self.n_roles, c, d) * 0.02)
        self.frame_embed = nn.Parameter(torch.randn(config.n_obs_steps, d) * 0.02)
        self.act_proj = nn.Linear(config.lang_dim, d)
        self.mod_proj = nn.Linear(config.lang_dim, d)
        pairs = config.enc_layers // 2  # layers alternate Local, Global, Local, Global, ...
        self.local_blocks = nn.ModuleList(
            EncoderBlock(d, config.n_heads, d, config.ff_mult) for _ in range(pairs))
        self.global_blocks = nn.ModuleList(
            EncoderBlock(d, config.n_heads, lang_cond, config.ff_mult) for _ in range(pairs))
        self.register_buffer("global_mask", global_attention_mask(
            self.n_roles, config.n_obs_steps, c, config.connectivity), persistent=False)
        # decoder
        dec_cond = d
        self.tau_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.dec_cond = nn.Sequential(nn.Linear(lang_cond + d, d), nn.SiLU(), nn.Linear(d, d))
        self.history_in = nn.Linear(3 * N_KEYPOINTS, d)
        self.future_in = nn.Linear(config.target_dim, d)
        self.step_embed = nn.Parameter(torch.randn(config.n_obs_steps + config.horizon, d) * 0.02)
        self.decoder = nn.ModuleList(
            DecoderBlock(d, config.n_heads, dec_cond, config.ff_mult)
            for _ in range(config.dec_layers))
        self.out_norm = AdaRMSNorm(d, dec_cond)
        self.out = nn.Linear(d, config.target_dim)
        self.register_buffer("decoder_mask",
                             decoder_attention_mask(config.n_obs_steps, config.horizon),
                             persistent=False)
        # progress head
        self.progress_head = nn.Sequential(nn.Linear(2 * d + lang_cond, d), nn.GELU(),
                                           nn.Linear(d, 1))

    # -- inputs ----------------------------------------------------------------------------

    def language_condition(self, task: Mapping[str, Any]) -> torch.Tensor:
        """(B, 2d) = [l_act ; l_mod] for the batch's subtasks (per the language variant)."""
        device = self.frame_embed.device
        mode = self.config.language
        n = len(task["action"])
        zeros = torch.zeros(n, self.config.d_model, device=device)
        if mode == "none":
            return torch.cat([zeros, zeros], dim=-1)

        def embed(words: list[str]) -> torch.Tensor:
            return torch.as_tensor(np.stack([self.language(w) for w in words]), device=device)

        if mode == "raw":
            return torch.cat([self.act_proj(embed(list(task["instruction"]))), zeros], dim=-1)
        return torch.cat([self.act_proj(embed(list(task["action"]))),
                          self.mod_proj(embed(list(task["modifier"])))], dim=-1)

    def select_points(self, points: torch.Tensor) -> torch.Tensor:
        """Keep ``n_points`` of the stored 32 per set: a random subset in training (more
        variety), evenly spaced ones at inference (deterministic)."""
        stored, wanted = points.shape[-2], self.config.n_points
        if stored == wanted:
            return points
        if self.training:
            idx = torch.randperm(stored, device=points.device)[:wanted]
        else:
            idx = torch.linspace(0, stored - 1, wanted, device=points.device).round().long()
        return points[..., idx, :]

    def geometry(self, obs: Mapping[str, torch.Tensor],
                 future: Mapping[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Un-normalised model inputs (and targets): points in the TCP-relative (or absolute)
        camera frame, the TCP that was subtracted, and the future trajectory target."""
        actor = obs["actor_points"].float()
        tcp = actor[:, -1, TCP_KEYPOINT]
        if self.config.coords == "absolute":
            tcp = torch.zeros_like(tcp)
        out = {
            "tcp": tcp,
            "frame_tcp": tcp_relative(actor[:, :, TCP_KEYPOINT], tcp),
            "actor": tcp_relative(actor, tcp),
            "patient": tcp_relative(self.select_points(obs["patient_points"].float()), tcp),
            "target": tcp_relative(self.select_points(obs["target_points"].float()), tcp),
        }
        if future is not None:
            out["target_traj"] = self.trajectory_target(obs, future, tcp)
        return out

    def trajectory_target(self, obs: Mapping[str, torch.Tensor],
                          future: Mapping[str, torch.Tensor], tcp: torch.Tensor) -> torch.Tensor:
        """(B, H, target_dim): the keypoints of the commanded future poses (TCP-relative) +
        gripper, or Cartesian deltas. Commanded, not observed: the controller trails its target,
        and the predicted keypoints are sent back as commands (see
        :func:`policies.common.keypoint_actions.commanded_keypoints`)."""
        actions = future["actions"].float()
        if self.config.output == "delta":
            deltas = delta_targets(actions.cpu().numpy(), obs["eef_pos"][:, -1].cpu().numpy(),
                                   obs["eef_quat"][:, -1].cpu().numpy())
            return torch.as_tensor(deltas, dtype=torch.float32, device=actions.device)
        commanded = commanded_keypoints(actions, future["actor_points"],
                                        obs["cam_extrinsics"][:, -1])
        keypoints = tcp_relative(commanded, tcp)
        return torch.cat([keypoints.flatten(2), actions[..., 6:7]], dim=-1)

    def normalize_points(self, geo: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if "points" not in self.normalizer:
            return geo
        out = dict(geo)
        for key in ("actor", "patient", "target"):
            out[key] = self.normalizer.normalize("points", geo[key])
        return out

    # -- encoder ---------------------------------------------------------------------------

    def encode(self, geo: Mapping[str, torch.Tensor], lang: torch.Tensor,
               has_target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns the memory, i.e. the current-frame CLS tokens (B, R*n_cls, d) ordered
        [role][cls], and its key mask (B, 1, 1, R*n_cls)."""
        cfg = self.config
        actor, patient, target = geo["actor"], geo["patient"], geo["target"]
        b, t = actor.shape[:2]
        c, d = cfg.n_cls, cfg.d_model
        feats_actor = self.point_mlp(actor) + self.keypoint_embed.weight
        feats_patient, feats_target = self.point_mlp(patient), self.point_mlp(target)
        if cfg.merged_entities:
            groups = [torch.cat([feats_actor, feats_patient, feats_target], dim=2)]
            roles = [ACTOR]
            n_pts = patient.shape[2]
            key_ok = torch.ones(b, t, c + groups[0].shape[2], dtype=torch.bool, device=actor.device)
            key_ok[:, :, c + N_KEYPOINTS + n_pts:] = has_target.view(b, 1, 1)
            local_masks = [key_ok.view(b * t, 1, 1, -1)]
        else:
            groups, roles = [feats_actor, feats_patient, feats_target], [ACTOR, PATIENT, TARGET]
            local_masks = [None, None, None]
        role_e = self.role_embed.weight
        cls = (self.cls_tokens[:, None, :, :] + self.frame_embed[None, :, None, :]
               + role_e[roles][:, None, None, :])  # (R, T, c, d)
        cls = cls[None].expand(b, -1, -1, -1, -1).reshape(b, len(roles), t, c, d)
        gmask = self.global_mask
        if not cfg.merged_entities:
            gmask = mask_missing_target(gmask, t, c, has_target)
        # The last pair only has to produce the current-frame CLS tokens (the memory).
        current = (torch.arange(len(roles), device=actor.device)[:, None] * t * c
                   + (t - 1) * c + torch.arange(c, device=actor.device)).flatten()
        pairs = len(self.local_blocks)
        for i, (local, glob) in enumerate(zip(self.local_blocks, self.global_blocks,
                                              strict=True)):
            last = i == pairs - 1
            new_cls = []
            for r, (role, group) in enumerate(zip(roles, groups, strict=True)):
                seq = torch.cat([cls[:, r], group], dim=2).view(b * t, -1, d)
                cond = role_e[role].expand(b * t, d)
                seq = local(seq, cond, mask=local_masks[r],
                            rows=slice(0, c) if last else None).view(b, t, -1, d)
                new_cls.append(seq[:, :, :c])
                if not last:  # the last Local layer returns the CLS rows only
                    groups[r] = seq[:, :, c:]
            tokens = torch.stack(new_cls, dim=1).reshape(b, -1, d)
            if last:
                memory = glob(tokens, lang, mask=gmask, rows=current)
            else:
                cls = glob(tokens, lang, mask=gmask).view(b, len(roles), t, c, d)
        memory_ok = torch.ones(b, len(roles), c, dtype=torch.bool, device=actor.device)
        if not cfg.merged_entities:
            memory_ok[:, TARGET] = has_target.view(b, 1)
        return memory, memory_ok.view(b, 1, 1, -1)

    def role_summary(self, memory: torch.Tensor, role: int) -> torch.Tensor:
        """(B, d) mean of one role's current-frame CLS tokens in ``memory`` (B, R*n_cls, d)."""
        b, _, d = memory.shape
        roles = memory.view(b, self.n_roles, self.config.n_cls, d)
        return roles[:, 0 if self.config.merged_entities else role].mean(1)

    def patient_summary(self, memory: torch.Tensor) -> torch.Tensor:
        """C_P: the current-frame patient summary (the merged entity in that variant)."""
        return self.role_summary(memory, PATIENT)

    def target_summary(self, memory: torch.Tensor) -> torch.Tensor:
        """C_T: the current-frame target summary (the merged entity in that variant)."""
        return self.role_summary(memory, TARGET)

    def progress(self, patient: torch.Tensor, target: torch.Tensor,
                 lang: torch.Tensor) -> torch.Tensor:
        """Progress logits (B,) from (C_P, C_T) and the language condition."""
        return self.progress_head(torch.cat([patient, target, lang], dim=-1)).squeeze(-1)

    # -- decoder ---------------------------------------------------------------------------

    def flow_condition(self, lang: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """(B, d) decoder condition from [l_act; l_mod] (B, 2d) and flow time tau (B,)."""
        return self.dec_cond(torch.cat([lang, self.tau_mlp(
            timestep_embedding(tau, self.config.d_model))], dim=-1))

    def decode(self, z: torch.Tensor, history_tokens: torch.Tensor,
               memory_kv: list[tuple[torch.Tensor, torch.Tensor]],
               modulations: list[tuple[torch.Tensor, ...]], out_modulation: torch.Tensor,
               memory_ok: torch.Tensor) -> torch.Tensor:
        """Velocity (B, H, target_dim) from precomputed per-block memory keys/values and
        conditioning (see :class:`DecoderBlock`)."""
        x = torch.cat([history_tokens, self.future_in(z)], dim=1) + self.step_embed
        for block, kv, mods in zip(self.decoder, memory_kv, modulations, strict=True):
            x = block(x, kv, mods, self.decoder_mask, memory_ok)
        h, _ = self.out_norm(x[:, history_tokens.shape[1]:], out_modulation)
        return self.out(h)

    def velocity(self, z: torch.Tensor, tau: torch.Tensor, history: torch.Tensor,
                 memory: torch.Tensor, memory_ok: torch.Tensor,
                 lang: torch.Tensor) -> torch.Tensor:
        """Predicted flow velocity dz/dtau (B, H, target_dim) at noisy trajectory ``z``."""
        cond = self.flow_condition(lang, tau)
        return self.decode(z, self.history_in(history),
                           [block.memory_kv(memory) for block in self.decoder],
                           [block.modulations(cond) for block in self.decoder],
                           self.out_norm.modulation(cond), memory_ok)

    @torch.no_grad()
    def sample(self, history: torch.Tensor, memory: torch.Tensor, memory_ok: torch.Tensor,
               lang: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Integrate the flow from noise at tau=1 to a trajectory at tau=0 (Euler steps)."""
        return self.integrate(self.noise(history.shape[0], generator).to(history.device),
                              history, memory, memory_ok, lang)

    def noise(self, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """The flow's starting point at tau=1 (drawn on the CPU, so seeds agree across devices)."""
        return torch.randn(batch, self.config.horizon, self.config.target_dim,
                           generator=generator, device="cpu")

    def integrate(self, z: torch.Tensor, history: torch.Tensor, memory: torch.Tensor,
                  memory_ok: torch.Tensor, lang: torch.Tensor) -> torch.Tensor:
        """Euler-integrate noise ``z`` (tau=1) to a trajectory (tau=0).

        Same result as calling :meth:`velocity` per step; what does not change between steps
        (history tokens, memory keys/values) is computed once, and the conditioning of all
        steps in one batch.
        """
        b, steps = history.shape[0], self.config.flow_steps
        taus = 1.0 - torch.arange(steps, device=history.device) / steps
        cond = self.flow_condition(lang.repeat(steps, 1), taus.repeat_interleave(b))
        per_step = [[m.split(b) for m in block.modulations(cond)] for block in self.decoder]
        out_mods = self.out_norm.modulation(cond).split(b)
        history_tokens = self.history_in(history)
        memory_kv = [block.memory_kv(memory) for block in self.decoder]
        for i in range(steps):
            mods = [tuple(m[i] for m in block_mods) for block_mods in per_step]
            z = z - self.decode(z, history_tokens, memory_kv, mods, out_mods[i],
                                memory_ok) / steps
        return z

    # -- training --------------------------------------------------------------------------

    def compute_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        cfg = self.config
        task = batch["task"]
        has_target = torch.as_tensor(task["has_target"], device=self.frame_embed.device).bool()
        lang = self.language_condition(task)
        geo = self.geometry(batch["obs"], batch["future"])
        # RPC acts on the patient and target sets before a merged-entity model pools them,
        # so the merged ablation differs from the full model in its encoder only (Table V).
        if self.training and cfg.rpc_prob > 0:
            b = has_target.shape[0]
            flags = torch.rand(2, b, device=has_target.device) < cfg.rpc_prob
            geo["patient"], geo["target"] = role_aware_point_collapse(
                geo["patient"], geo["target"], geo["frame_tcp"], flags[0], flags[1] & has_target,
                cfg.rpc_nearest)
        normed = self.normalize_points(geo)
        memory, memory_ok = self.encode(normed, lang, has_target)
        target = geo["target_traj"]
        if "target" in self.normalizer:
            target = self.normalizer.normalize("target", target)
        noise = torch.randn_like(target)
        tau = torch.rand(target.shape[0], device=target.device)
        z = (1 - tau.view(-1, 1, 1)) * target + tau.view(-1, 1, 1) * noise
        history = normed["actor"].flatten(2)
        flow_loss = F.mse_loss(self.velocity(z, tau, history, memory, memory_ok, lang),
                               noise - target)
        reference = self.target_summary(memory)
        if (~has_target).any() and "start" in batch:
            rows = (~has_target).nonzero().squeeze(1)
            start = {k: v[rows] for k, v in batch["start"].items()}
            reference = reference.index_copy(
                0, rows, self.start_reference(start, lang[rows], has_target[rows]))
        logits = self.progress(self.patient_summary(memory), reference, lang)
        progress_loss = F.binary_cross_entropy_with_logits(logits, batch["progress"].float())
        loss = flow_loss + cfg.progress_weight * progress_loss
        return loss, {"flow_loss": flow_loss.item(), "progress_loss": progress_loss.item()}

    def start_reference(self, start: Mapping[str, torch.Tensor], lang: torch.Tensor,
                        has_target: torch.Tensor) -> torch.Tensor:
        """Patient summary of the subtask's first frame, encoded as the policy sees it on its
        first call after reset (that frame repeated over the whole window)."""
        window = {k: v[:, None].expand(-1, self.config.n_obs_steps, *v.shape[1:])
                  for k, v in start.items()}
        normed = self.normalize_points(self.geometry(window))
        memory, _ = self.encode(normed, lang, has_target)
        return self.patient_summary(memory)
