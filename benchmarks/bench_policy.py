"""GraphPoint inference latency per 10-action chunk (the paper's 7.8 Hz policy-only figure).

One chunk = the encoder once + ``flow_steps`` (10) Euler steps of the decoder, batch 1, plus the
Kabsch pose recovery and camera-to-world conversion that :class:`GraphPointPolicy` does. Measured
on untrained weights (latency does not depend on the values) with the fake text encoder
(the real one only fills the embedding cache, outside the loop), with the inference thread
count the policies use (one, see ``policies.common.runtime``; ``--threads`` overrides).

Targets: >= 20 Hz for ``small`` and >= 7.8 Hz (the paper's RTX 5090 figure) for ``paper``.
``--train-steps N`` also times N optimisation steps per config (sizing ``small``), with
``--train-precision float32,bfloat16`` side by side (bf16 autocast of the forward pass, as
``comani train --precision``) and ``--device cuda`` on a GPU (then timed with CUDA syncs).
CPU time per chunk is reported beside wall time: with one thread it approximates the latency on
an idle machine. Results go to ``benchmarks/results/bench_policy-<time>.json`` with the CPU
count and load average, because on shared machines the load changes the numbers by a factor.

    python benchmarks/bench_policy.py --configs small,paper --calls 30
    python benchmarks/bench_policy.py --configs paper --encoder-precision float32,bfloat16
    python benchmarks/bench_policy.py --configs small,paper --freeze yes,no
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

# Before torch starts OpenMP: spinning worker threads make 2 threads ~10x slower than 1 on an
# oversubscribed machine (measured: small 526 ms -> 46 ms per chunk at load average 10).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(REPO))

TARGET_HZ = {"small": 20.0, "paper": 7.8}


def synthetic_observation(n_points: int = 32, seed: int = 0) -> dict[str, np.ndarray]:
    """A plausible camera-frame observation (gripper above two objects)."""
    from comani.sim.gripper_keypoints import gripper_keypoints

    rng = np.random.default_rng(seed)
    rot = np.diag([1.0, -1.0, -1.0])
    return {
        "actor_points": gripper_keypoints(np.array([0.0, 0.0, 1.0]), rot, 0.08),
        "patient_points": rng.normal([0.1, 0.1, 1.1], 0.02, (n_points, 3)),
        "target_points": rng.normal([-0.1, 0.1, 1.1], 0.04, (n_points, 3)),
        "cam_extrinsics": np.eye(4),
        "eef_pos": np.zeros(3),
        "eef_quat": np.array([1.0, 0.0, 0.0, 0.0]),
    }


def time_config(name: str, calls: int, warmup: int, encoder_precision: str = "float32",
                threads: int | None = None, freeze: bool = True,
                device: str = "cpu") -> dict[str, Any]:
    import torch

    from comani.tasks import suite_tasks
    from policies.graphpoint import make_policy

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "untrained model" is the point here
        policy = make_policy(config=name, text_encoder="fake", threads=threads,
                             encoder_precision=encoder_precision, freeze=freeze, device=device)
    task = suite_tasks("mod")[0]
    policy.reset(task.instruction, task.subtasks[0])
    obs = synthetic_observation()
    for _ in range(warmup):
        policy.infer(obs)
    seconds, cpu_seconds = [], []
    with torch.inference_mode():
        for _ in range(calls):
            start, cpu_start = time.perf_counter(), time.process_time()
            out = policy.infer(obs)
            seconds.append(time.perf_counter() - start)
            cpu_seconds.append(time.process_time() - cpu_start)
    assert out["actions"].shape == (10, 7)
    median = statistics.median(seconds)
    cfg = policy.model.config
    return {
        "config": name, "device": device, "encoder_precision": encoder_precision,
        "freeze": freeze,
        "threads": torch.get_num_threads(), "d_model": cfg.d_model,
        "enc_layers": cfg.enc_layers, "dec_layers": cfg.dec_layers, "n_points": cfg.n_points,
        "flow_steps": cfg.flow_steps,
        "parameters": sum(p.numel() for p in policy.model.parameters()),
        "median_ms": 1e3 * median, "p95_ms": 1e3 * float(np.percentile(seconds, 95)),
        "cpu_median_ms": 1e3 * statistics.median(cpu_seconds),
        "chunks_per_s": 1.0 / median, "target_hz": TARGET_HZ.get(name),
        "meets_target": (1.0 / median) >= TARGET_HZ.get(name, 0.0),
    }


def time_training(name: str, steps: int, precision: str = "float32", device: str = "cpu",
                  batch_size: int | None = None, warmup: int = 2) -> dict[str, Any]:
    """Seconds per optimisation step (forward + backward + AdamW) at the config's batch size,
    on synthetic windows; what sizes the ``small`` config for a 2-core CPU. ``precision``
    ``bfloat16`` runs the loss under autocast, exactly as the training loop does."""
    import tempfile

    import torch
    from torch.utils.data import default_collate

    from comani.tasks import suite_tasks
    from policies.common.dataset import to_device, write_synthetic_dataset
    from policies.graphpoint import GraphPointModel, get_config
    from policies.graphpoint.training import build_language_cache, fit_normalizer, make_dataset

    cfg = get_config(name, text_encoder="fake",
                     **({"batch_size": batch_size} if batch_size else {}))
    with tempfile.TemporaryDirectory() as tmp:
        data = write_synthetic_dataset(Path(tmp) / "bench.hdf5", suite_tasks("mod")[:4],
                                       demos_per_task=4, length=60)
        dataset = make_dataset(data, cfg, split=None)
        model = GraphPointModel(cfg, build_language_cache(cfg))
        model.normalizer = fit_normalizer(model, dataset)
        rng = np.random.default_rng(0)
        batches = [default_collate([dataset[int(i)] for i in rng.choice(len(dataset),
                                                                         cfg.batch_size)])
                   for _ in range(2)]
    model.to(device)
    batches = [to_device(b, device) for b in batches]
    torch.manual_seed(0)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    autocast = torch.autocast(torch.device(device).type, dtype=torch.bfloat16,
                              enabled=precision == "bfloat16")
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    seconds, cpu_seconds, losses = [], [], []
    for step in range(steps + warmup):  # warm-up steps: allocator, kernels, autotuning
        sync()
        start, cpu_start = time.perf_counter(), time.process_time()
        with autocast:
            loss, _ = model.compute_loss(batches[step % 2])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        sync()
        losses.append(float(loss.detach()))
        if step >= warmup:
            seconds.append(time.perf_counter() - start)
            cpu_seconds.append(time.process_time() - cpu_start)
    median = statistics.median(seconds)
    return {"config": name, "precision": precision, "device": device,
            "batch_size": cfg.batch_size, "train_step_s": median, "steps_per_s": 1.0 / median,
            "train_step_cpu_s": statistics.median(cpu_seconds), "losses": losses,
            "hours_for_config_steps": median * cfg.steps / 3600, "config_steps": cfg.steps}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default="small,paper")
    parser.add_argument("--calls", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (default: the policies' inference default, 1)")
    parser.add_argument("--encoder-precision", default="float32",
                        help="comma-separated: float32 and/or bfloat16 (the encoder only)")
    parser.add_argument("--freeze", default="yes",
                        help="comma-separated: yes (the policy's default: TorchScript-frozen "
                             "encoder and flow integration) and/or no (eager)")
    parser.add_argument("--train-steps", type=int, default=0,
                        help="also time this many training steps per config")
    parser.add_argument("--train-precision", default="float32",
                        help="comma-separated: float32 and/or bfloat16 (training autocast)")
    parser.add_argument("--train-warmup", type=int, default=2,
                        help="untimed training steps first (allocator, CUDA kernels)")
    parser.add_argument("--batch-size", type=int, default=None,
                        help="training batch size (default: each config's)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args(argv)

    import torch

    from comani.benchmark_results import write_benchmark_result
    from policies.common.runtime import resolve_device, set_inference_threads

    args.threads = set_inference_threads(args.threads)
    args.device = resolve_device(args.device)
    load_before = os.getloadavg()
    def items(text: str) -> list[str]:
        return [item.strip() for item in text.split(",") if item.strip()]

    names, precisions = items(args.configs), items(args.encoder_precision)
    choices = {"yes": True, "no": False}
    try:
        freezes = [choices[item] for item in items(args.freeze)]
    except KeyError as bad:
        parser.error(f"--freeze {bad}: give yes, no or yes,no")
    training = []
    for name, precision in [(n, p) for n in names for p in items(args.train_precision)
                            if args.train_steps]:
        row = time_training(name, args.train_steps, precision, args.device, args.batch_size,
                            args.train_warmup)
        training.append(row)
        # printed at once: the next precision or the latency rows can take long or fail
        print(f"{row['config']:>6} ({row['precision']}, {row['device']}): "
              f"{row['train_step_s']:.3f} s per training step at batch "
              f"{row['batch_size']} = {row['steps_per_s']:.2f} steps/s (CPU time "
              f"{row['train_step_cpu_s']:.3f} s) -> {row['hours_for_config_steps']:.1f} h for "
              f"{row['config_steps']} steps", flush=True)
    rows = []
    for name in names:
        for precision in precisions:
            for freeze in freezes:
                try:
                    rows.append(time_config(name, args.calls, args.warmup, precision,
                                            args.threads, freeze, args.device))
                except Exception as exc:  # a failed row must not lose the others
                    rows.append({"config": name, "encoder_precision": precision,
                                 "freeze": freeze, "error": f"{type(exc).__name__}: {exc}"})
    report = {"torch": torch.__version__, "threads": args.threads,
              "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
              "load_average_before": load_before, "results": rows, "training": training}
    for row in rows:
        if "error" in row:
            print(f"{row['config']:>6} ({row['encoder_precision']} encoder): FAILED "
                  f"{row['error']}")
            continue
        verdict = "meets" if row["meets_target"] else "MISSES"
        target = (f"{verdict} the {row['target_hz']} Hz target" if row["target_hz"]
                  else "no target for this size")
        frozen = ", frozen" if row["freeze"] else ""
        print(f"{row['config']:>6} ({row['encoder_precision']} encoder{frozen}, "
              f"{row['threads']} thread(s)): "
              f"{row['median_ms']:7.1f} ms median, {row['p95_ms']:7.1f} ms "
              f"p95 per 10-action chunk -> {row['chunks_per_s']:5.1f} Hz ({target}); "
              f"CPU time {row['cpu_median_ms']:.1f} ms")
    print(f"load average before/after: {load_before[0]:.1f} / {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} CPUs")
    path = write_benchmark_result("bench_policy", report, args.out)
    print(f"wrote {path}")
    return report


if __name__ == "__main__":
    main()
