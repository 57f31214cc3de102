"""Point Policy (Haldar et al.): point tracks in, future robot points out, pose by rigid fit.

Every tracked point becomes one token carrying its recent track (``n_obs_steps`` frames, camera
frame): the six actor keypoints and the patient and target points. As the paper adapts it, the
frozen embedding of the full instruction is projected into one more token appended to the
sequence; a readout token carries the gripper command. A transformer encoder mixes the tokens;
each actor token predicts its own future track (``horizon`` steps, as offsets from its current
position), and the executable TCP pose at each future step is the least-squares rigid fit of the
six predicted keypoints (:func:`policies.common.keypoint_actions.fit_pose`), taken to the world
frame with the camera extrinsics.

The future track a token learns is that keypoint on the *commanded* TCP pose (the dataset's
absolute action), not where the keypoint was observed later
(:func:`policies.common.keypoint_actions.commanded_keypoints` says why).

With ``action_space="delta"`` the network is the same; only the pose recovery changes: the
motion from the current keypoints' fit to each predicted fit is applied to the observed TCP pose
(:meth:`PointPolicyModel.applied_to_tcp`).

Point Policy tracks points found by segmentation; the policy declares ``point_mode = "track"``
(see the package), so CoMani's oracle perception draws the points on each entity's visible
surface once and keeps the same surface points for the whole episode, moved rigidly with it,
which stands in for the tracker's correspondences; its training data is perceived the same way
(``comani dataset add-obs --point-mode track``; see ``docs/baselines.md``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from policies.baselines.action_space import (
    DELTA,
    absolute_to_delta,
    current_tcp,
    delta_to_absolute,
)
from policies.baselines.base import (
    PROPRIO_KEYS,
    BaselineModel,
    decode_actions,
    fit_normalizer,
    last_frames,
)
from policies.baselines.point_policy.configuration_point_policy import PointPolicyConfig
from policies.common.keypoint_actions import (
    commanded_keypoints,
    keypoints_to_poses,
    rotvec_to_matrix,
)
from policies.common.language import EmbeddingCache
from policies.common.normalization import FeatureStats, Normalizer

NUM_ACTOR_POINTS = 6
POINT_KEYS = ("actor_points", "patient_points", "target_points")


def stride_points(points: torch.Tensor, count: int) -> torch.Tensor:
    """Keep ``count`` of (..., P, 3) evenly (fixed indices: tokens stay the same surface points)."""
    total = points.shape[-2]
    if total <= count:
        return points
    return points[..., torch.linspace(0, total - 1, count, device=points.device).long(), :]


class PointPolicyModel(BaselineModel):
    #: 2: future tracks are the keypoints of the commanded poses (1 used the observed ones).
    code_version = 2
    observation_keys = frozenset({*POINT_KEYS, "cam_extrinsics", *PROPRIO_KEYS})
    future_keys = ("actions", "actor_points")

    @classmethod
    def fit_normalizer(cls, dataset: Any) -> Normalizer:
        """One isotropic scale for every point (same camera frame, so geometry keeps its shape).
        Target points are zeros for rotate tasks, so only actor and patient points are fitted."""
        normalizer = fit_normalizer(dataset)
        points = np.concatenate([dataset.all_frames("actor_points").reshape(-1, 3),
                                 dataset.all_frames("patient_points").reshape(-1, 3)])
        normalizer.fit("points", points, mode="scale")
        return normalizer

    @classmethod
    def add_identity_stats(cls, normalizer: Normalizer) -> None:
        normalizer.stats["points"] = FeatureStats.fit(np.zeros((1, 3)), "identity")

    def __init__(self, config: PointPolicyConfig, normalizer: Normalizer,
                 embeddings: EmbeddingCache) -> None:
        super().__init__(config, normalizer, embeddings)
        d = config.d_model
        self.track_embed = nn.Sequential(nn.Linear(3 * config.n_obs_steps, d), nn.GELU(),
                                         nn.Linear(d, d))
        #: role of each token: 0 actor, 1 patient, 2 target, 3 language, 4 gripper readout
        self.role_embed = nn.Embedding(5, d)
        self.actor_index_embed = nn.Embedding(NUM_ACTOR_POINTS, d)
        self.language_project = nn.Linear(config.language_dim, d)
        self.readout = nn.Parameter(torch.zeros(1, 1, d))
        layer = nn.TransformerEncoderLayer(d, config.n_heads, config.ff_dim, config.dropout,
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, config.layers,
                                                 enable_nested_tensor=False)
        self.track_head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 3 * config.horizon))
        self.gripper_head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, config.horizon))

    def _tracks(self, obs: Mapping[str, torch.Tensor], key: str) -> torch.Tensor:
        """(B, P, T*3) normalised tracks of one role."""
        points = obs[key].float().to(self.device)  # (B, T, P, 3)
        if key != "actor_points":
            points = stride_points(points, self.config.object_points)
        points = self.normalizer.normalize("points", points)
        return points.permute(0, 2, 1, 3).flatten(2)

    def forward(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised future actor tracks (B, H, 6, 3) and gripper commands (B, H)."""
        obs = last_frames(batch["obs"], self.config.n_obs_steps)
        cfg = self.config
        actor, patient, target = (self._tracks(obs, k) for k in POINT_KEYS)
        b = actor.shape[0]
        roles = self.role_embed.weight
        tokens = torch.cat([
            self.track_embed(actor) + roles[0] + self.actor_index_embed.weight,
            self.track_embed(patient) + roles[1],
            self.track_embed(target) + roles[2],
            (self.language_project(self.language(batch)) + roles[3])[:, None],
            self.readout.expand(b, -1, -1) + roles[4],
        ], dim=1)
        # rotate tasks have no target: their all-zero target points are masked out
        no_target = obs["target_points"].to(self.device).abs().flatten(1).amax(-1) == 0
        mask = torch.zeros(tokens.shape[:2], dtype=torch.bool, device=self.device)
        start = NUM_ACTOR_POINTS + patient.shape[1]
        mask[:, start:start + target.shape[1]] = no_target[:, None]
        out = self.transformer(tokens, src_key_padding_mask=mask)
        current = actor.view(b, NUM_ACTOR_POINTS, cfg.n_obs_steps, 3)[:, :, -1]
        offsets = self.track_head(out[:, :NUM_ACTOR_POINTS]).view(b, NUM_ACTOR_POINTS,
                                                                  cfg.horizon, 3)
        future = (current[:, :, None] + offsets).transpose(1, 2)
        return future, self.gripper_head(out[:, -1])

    def command_keypoints(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """(B, H, 6, 3) keypoints of the future window's commanded TCP poses."""
        horizon = self.config.horizon
        future = batch["future"]
        return commanded_keypoints(future["actions"][:, :horizon].to(self.device),
                                   future["actor_points"][:, :horizon].to(self.device),
                                   batch["obs"]["cam_extrinsics"][:, -1].to(self.device))

    def compute_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        horizon = self.config.horizon
        future, gripper = self(batch)
        target_points = self.normalizer.normalize("points", self.command_keypoints(batch))
        target_gripper = batch["future"]["actions"][:, :horizon, 6].float().to(self.device)
        point_loss = nn.functional.mse_loss(future, target_points)
        gripper_loss = nn.functional.mse_loss(gripper, target_gripper)
        loss = point_loss + self.config.gripper_weight * gripper_loss
        return loss, {"points": float(point_loss.detach()),
                      "gripper": float(gripper_loss.detach())}

    @staticmethod
    def applied_to_tcp(poses: np.ndarray, obs: Mapping[str, torch.Tensor]) -> np.ndarray:
        """Delta action space: the motion from the current keypoints' rigid fit to each
        predicted fit (B, H, 6), applied to the observed TCP pose instead of taken as is."""
        current = obs["actor_points"][:, -1:].double().cpu().numpy()  # (B, 1, 6, 3)
        cam_to_world = obs["cam_extrinsics"][:, -1].double().cpu().numpy()
        fitted = torch.as_tensor(keypoints_to_poses(current, cam_to_world)[:, 0])  # (B, 6)
        predicted = torch.as_tensor(poses)
        delta = absolute_to_delta(torch.cat([predicted, torch.zeros_like(predicted[..., :1])],
                                            -1), fitted[:, :3], rotvec_to_matrix(fitted[:, 3:6]))
        tcp = current_tcp({k: obs[k].double().cpu() for k in ("eef_pos", "eef_quat")})
        return decode_actions(delta_to_absolute(delta, *tcp))[..., :6]

    @torch.no_grad()
    def predict_actions(self, batch: Mapping[str, Any],
                        generator: torch.Generator | None = None) -> np.ndarray:
        """Deterministic (``generator`` is accepted for the common interface and unused)."""
        future, gripper = self(batch)
        points = self.normalizer.unnormalize("points", future).double().cpu().numpy()
        cam_to_world = batch["obs"]["cam_extrinsics"][:, -1].double().cpu().numpy()  # (B, 4, 4)
        actions = np.empty((*points.shape[:2], 7))
        actions[..., :6] = keypoints_to_poses(points, cam_to_world)
        if self.config.action_space == DELTA:
            actions[..., :6] = self.applied_to_tcp(actions[..., :6], batch["obs"])
        actions[..., 6] = np.clip(gripper.double().cpu().numpy(), -1.0, 1.0)
        return actions
