"""The GPU check (``make gpu-check``): training and inference speed on CUDA, and the weighted PnP's gradients there.

Four measurements, written to ``--out`` (JSON) as they finish, each a few seconds to a minute on
an H100 (the whole check well under 5 minutes):

- ``train``: training steps of the paper's network (darknet53) at 608x608, batch 8, with the
  paper's losses (random targets), float32 and bfloat16 autocast with channels-last: images/s
  and peak memory;
- ``network``: the forward pass at inference, batch 1 and batch 8, float32 and bfloat16, eager
  and replayed as a CUDA graph: images/s;
- ``end_to_end``: network (batch 8, the fastest setting above) plus the B-10 fusion of a
  608x608 output holding 5 objects (a painted output, ``tests/painted_outputs.py``,
  since random weights detect nothing): images/s with the fusion after the network, and with
  the fusion in ``--fusion-workers`` processes overlapping the next batch's network pass. The
  paper reports 22 FPS on a TITAN X (30 ms network, 3-4 ms per object of fusion);
- ``pnp_gradcheck``: ``torch.autograd.gradcheck`` of ``weighted_pnp`` in float64 on the device,
  and the float32 forward of B = 1024 problems (ms).

Without CUDA it stops with an error, unless ``--device cpu`` is given (a much smaller check
that the script runs, what ``tests/test_gpu_check.py`` does with ``--quick``)::

    python tools/gpu_check.py --out gpu_check.json            # on a machine with CUDA
    python tools/gpu_check.py --device cpu --quick --out /tmp/check.json

A developer tool: it is not installed with the package.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from e2e_segpose.estimate import estimate_poses
from e2e_segpose.geometry import intrinsics_matrix
from e2e_segpose.layers import weighted_pnp
from e2e_segpose.layers.synthetic import random_pnp_problems
from e2e_segpose.losses import SegPoseLoss
from e2e_segpose.model import SegPoseNet
from e2e_segpose.recipe import OptimConfig
from e2e_segpose.train.baseline import make_optimizer, paper_loss, prepare_model, training_forward
from e2e_segpose.train.recipe_files import load_recipe

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the painted outputs: test support
from painted_outputs import painted_scene  # noqa: E402

NUM_CLASSES = 8
"""Object classes of the network, as for Occluded-LINEMOD."""
NUM_OBJECTS = 5
"""Objects per image in the end-to-end measurement, as in the paper's 22 FPS figure."""
TRANSLATIONS = [(-0.2, -0.1, 0.9), (0.0, -0.12, 0.8), (0.2, -0.08, 1.0), (-0.1, 0.12, 0.85), (0.15, 0.1, 0.75)]
LINEMOD_CAMERA = intrinsics_matrix(572.4114, 573.57043, 325.2611, 242.04899)
IMAGE_SIZE = (640, 480)


@dataclass(frozen=True)
class CheckSize:
    """What the check runs: the backbone, the input side, the batch and the repetitions."""

    backbone: str
    side: int
    batch: int
    steps: int
    pnp_batch: int


FULL = CheckSize(backbone="darknet53", side=608, batch=8, steps=10, pnp_batch=1024)
QUICK = CheckSize(backbone="tiny", side=128, batch=2, steps=2, pnp_batch=16)


def _synchronise(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _seconds_per_call(run: Callable[[], object], device: torch.device, repeats: int, warmup: int = 2) -> float:
    """Median wall time of ``run()`` over ``repeats`` calls after ``warmup`` calls, the device synchronised."""
    for _ in range(warmup):
        run()
    times = []
    for _ in range(repeats):
        _synchronise(device)
        tic = time.perf_counter()
        run()
        _synchronise(device)
        times.append(time.perf_counter() - tic)
    return float(np.median(times))


def _training_step_seconds(size: CheckSize, device: torch.device, optim: OptimConfig, criterion: SegPoseLoss) -> float:
    """Median seconds of one training step with random targets, under ``optim``'s precision and layout."""
    num_classes, num_kp = NUM_CLASSES, 8
    grid = (size.side // 8, size.side // 8)
    images = torch.rand(size.batch, 3, size.side, size.side, device=device)
    labels = torch.randint(0, num_classes + 1, (size.batch, *grid), device=device)
    keypoints = torch.rand(size.batch, *grid, num_kp, 2, device=device) * 10.0
    torch.manual_seed(0)
    model = prepare_model(SegPoseNet(num_classes, num_kp, backbone=size.backbone).to(device).train(), optim)
    optimizer = make_optimizer(model.parameters(), optim)

    def step() -> None:
        terms = criterion(training_forward(model, images, optim), labels, keypoints)
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        optimizer.step()

    return _seconds_per_call(step, device, size.steps)


def check_training(size: CheckSize, device: torch.device) -> dict[str, dict[str, float]]:
    """Images/s of training steps (paper losses, random targets) in float32 and in bf16 channels-last."""
    recipe = load_recipe("lmo")
    criterion = paper_loss(recipe, torch.ones(NUM_CLASSES + 1, device=device))
    results = {}
    for name, optim in (
        ("fp32", recipe.optim),
        ("bf16+channels_last", replace(recipe.optim, precision="bf16", channels_last=True)),
    ):
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        seconds = _training_step_seconds(size, device, optim, criterion)
        results[name] = {"images_per_s": size.batch / seconds, "step_ms": 1e3 * seconds}
        if device.type == "cuda":
            results[name]["peak_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    return results


def _graphed(model: SegPoseNet, images: torch.Tensor, bf16: bool) -> Callable[[], object]:
    """``model(images)`` captured once as a CUDA graph; the callable replays it."""
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream), torch.inference_mode(), torch.autocast("cuda", torch.bfloat16, enabled=bf16):
        for _ in range(3):  # warm-up on a side stream, as graph capture requires
            model(images)
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph), torch.inference_mode(), torch.autocast("cuda", torch.bfloat16, enabled=bf16):
        model(images)
    return graph.replay


def check_network(size: CheckSize, device: torch.device) -> dict[str, float]:
    """Inference images/s by batch (1 and ``size.batch``), precision and, on CUDA, eager or CUDA graph."""
    torch.manual_seed(0)
    model = SegPoseNet(NUM_CLASSES, backbone=size.backbone).to(device).eval().to(memory_format=torch.channels_last)
    results = {}
    for batch in sorted({1, size.batch}):
        images = torch.rand(batch, 3, size.side, size.side, device=device).contiguous(
            memory_format=torch.channels_last
        )
        for bf16 in (False, True):
            precision = "bf16" if bf16 else "fp32"

            def eager(bf16: bool = bf16, images: torch.Tensor = images) -> object:
                with torch.inference_mode(), torch.autocast(device.type, torch.bfloat16, enabled=bf16):
                    return model(images)

            runs = {"eager": eager}
            if device.type == "cuda":
                runs["cuda_graph"] = _graphed(model, images, bf16)
            for mode, run in runs.items():
                seconds = _seconds_per_call(run, device, repeats=max(size.steps, 20 // batch))
                results[f"batch{batch}_{precision}_{mode}_images_per_s"] = batch / seconds
    return results


def _fusion_job(job: tuple[object, np.ndarray]) -> int:
    """B-10 poses of one painted output (a process-pool task): the number of posed objects."""
    output, kp3d = job
    return len(estimate_poses(output, kp3d, LINEMOD_CAMERA, IMAGE_SIZE, "B-10")[0])


def check_end_to_end(
    size: CheckSize, device: torch.device, network_images_per_s: float, workers: int
) -> dict[str, float]:
    """Network plus B-10 fusion of 5 objects per image: sequential, and with the fusion in worker processes."""
    grid = (size.side // 8, size.side // 8)
    kp3d = np.stack([np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * 0.04] * NUM_CLASSES)
    kp3d = kp3d * (1.0 + 0.1 * np.arange(NUM_CLASSES))[:, None, None]
    output, _ = painted_scene(kp3d, LINEMOD_CAMERA, TRANSLATIONS, grid, IMAGE_SIZE)
    posed = _fusion_job((output, kp3d))
    fusion_seconds = _seconds_per_call(lambda: _fusion_job((output, kp3d)), torch.device("cpu"), size.steps)
    network_seconds = 1.0 / network_images_per_s
    images = max(4 * workers, 8)
    with ProcessPoolExecutor(workers) as pool:
        list(pool.map(_fusion_job, [(output, kp3d)] * workers))  # start the workers
        tic = time.perf_counter()
        posed_all = list(pool.map(_fusion_job, [(output, kp3d)] * images))
        pooled_seconds = (time.perf_counter() - tic) / images
    return {
        "objects_posed": posed,
        "fusion_ms_per_image": 1e3 * fusion_seconds,
        "fusion_ms_per_object": 1e3 * fusion_seconds / NUM_OBJECTS,
        "sequential_images_per_s": 1.0 / (network_seconds + fusion_seconds),
        "fusion_workers": workers,
        "pooled_fusion_images_per_s": 1.0 / pooled_seconds,
        "overlapped_images_per_s": 1.0 / max(network_seconds, pooled_seconds),
        "all_posed_in_pool": all(p == posed for p in posed_all),
    }


def check_pnp(size: CheckSize, device: torch.device) -> dict[str, float | bool]:
    """float64 gradcheck of the weighted PnP on ``device``, and the float32 forward time of a large batch."""
    small = random_pnp_problems(2, keypoints=8, candidates=2, noise_px=1.0, seed=0)
    inputs = tuple(v.to(device).requires_grad_(True) for v in (small.x3d, small.x2d, small.weight))
    K = small.K.to(device)

    def layer(x3d: torch.Tensor, x2d: torch.Tensor, weight: torch.Tensor) -> tuple[torch.Tensor, ...]:
        result = weighted_pnp(x3d, x2d, weight, K)
        return result.R, result.t

    passed = torch.autograd.gradcheck(layer, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)
    big = random_pnp_problems(size.pnp_batch, keypoints=8, candidates=10, noise_px=1.0, seed=1)
    tensors = [v.to(device, torch.float32) for v in (big.x3d, big.x2d, big.weight, big.K)]
    seconds = _seconds_per_call(lambda: weighted_pnp(*tensors), device, repeats=size.steps)
    converged = float(weighted_pnp(*tensors).converged.float().mean())
    return {
        "gradcheck_float64": bool(passed),
        f"forward_B{size.pnp_batch}_float32_ms": 1e3 * seconds,
        "converged_fraction": converged,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("gpu_check.json"), help="JSON file of the figures")
    parser.add_argument("--device", default="cuda", help="cuda (default) or cpu (a smoke run with --quick)")
    parser.add_argument("--quick", action="store_true", help="tiny network, small input, few steps")
    parser.add_argument("--fusion-workers", type=int, default=8, help="processes for the pooled fusion (default 8)")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("gpu_check: error: no CUDA device here (use --device cpu --quick for a smoke run)", file=sys.stderr)
        return 2
    if args.fusion_workers < 1:
        print("gpu_check: error: --fusion-workers must be at least 1", file=sys.stderr)
        return 2
    device = torch.device(args.device)
    size = QUICK if args.quick else FULL
    report: dict[str, object] = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "size": size.__dict__,
    }

    def save(key: str, value: object) -> None:
        report[key] = value
        args.out.write_text(json.dumps(report, indent=2) + "\n")
        print(f"{key}: {json.dumps(value)}", flush=True)

    save("train", check_training(size, device))
    network = check_network(size, device)
    save("network", network)
    best_batch = max(v for k, v in network.items() if k.startswith(f"batch{size.batch}_"))
    save("end_to_end", check_end_to_end(size, device, best_batch, args.fusion_workers))
    save("pnp", check_pnp(size, device))
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
