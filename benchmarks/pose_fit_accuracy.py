"""Pose recovery from predicted gripper keypoints: the paper's six-keypoint fit against the
four rigid keypoints (root, finger bases, TCP) that CoMani used before.

Random top-down-ish gripper poses and openings; i.i.d. Gaussian noise on every keypoint (a
stand-in for prediction error); both fits recover the TCP pose; prints the mean and 95th
percentile position (mm) and rotation (deg) errors per noise level.

    .venv/bin/python benchmarks/pose_fit_accuracy.py [--trials 20000]
"""

from __future__ import annotations

import argparse

import numpy as np

from comani.sim.gripper_keypoints import (
    RIGID_KEYPOINTS,
    gripper_keypoints,
    kabsch,
    reference_keypoints,
)
from comani.sim.rotations import rotvec_to_matrix
from policies.common.keypoint_actions import fit_pose


def four_point_fit(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    opening = float(np.clip(np.linalg.norm(points[3] - points[4]), 0.0, 0.08))
    idx = list(RIGID_KEYPOINTS)
    rot, trans = kabsch(reference_keypoints(opening)[idx], points[idx])
    return trans, rot


def errors(fit, truth_pos, truth_rot, points) -> tuple[float, float]:
    pos, rot = fit(points)
    cos = np.clip((np.trace(rot.T @ truth_rot) - 1) / 2, -1.0, 1.0)
    return 1000 * float(np.linalg.norm(pos - truth_pos)), float(np.degrees(np.arccos(cos)))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--trials", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    print("noise_mm  fit        pos_mean_mm pos_p95_mm rot_mean_deg rot_p95_deg")
    for noise_mm in (1.0, 5.0, 10.0):
        results = {"six": [], "four": []}
        for _ in range(args.trials):
            pos = rng.uniform(-0.3, 0.3, 3)
            rot = rotvec_to_matrix(rng.normal(0, 1.0, 3))
            opening = rng.uniform(0.0, 0.08)
            points = gripper_keypoints(pos, rot, opening)
            noisy = points + rng.normal(0, noise_mm / 1000, points.shape)
            results["six"].append(errors(fit_pose, pos, rot, noisy))
            results["four"].append(errors(four_point_fit, pos, rot, noisy))
        for name, values in results.items():
            arr = np.array(values)
            print(f"{noise_mm:8.1f}  {name:9s} {arr[:, 0].mean():11.2f} "
                  f"{np.percentile(arr[:, 0], 95):10.2f} {arr[:, 1].mean():12.2f} "
                  f"{np.percentile(arr[:, 1], 95):11.2f}")


if __name__ == "__main__":
    main()
