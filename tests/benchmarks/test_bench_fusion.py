"""Fusion time per object: a 76 x 76 grid (608 x 608 input), 5 objects in a 640 x 480 image.

The paper reports 3-4 ms per object for its fusion (B-10, TITAN X machine, CPU RANSAC).
``estimate_poses`` times the whole fusion of one strategy; the instance detection alone, which
evaluation shares between the strategies, is timed apart.
Each benchmark records ``ms_per_object`` (mean time per image / 5) in ``extra_info``, and runs
with torch's default intra-op threads and with one thread: the fusion's tensors are small, and
on a machine whose cores are busy with other work the multi-threaded ops wait for a free core.
Run with ``make bench`` (``pytest tests/benchmarks --benchmark-enable``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from e2e_segpose.estimate import estimate_poses
from e2e_segpose.fusion.instances import detect_instances
from e2e_segpose.fusion.selection import correspondences

from painted_outputs import painted_scene
from synthetic_outputs import BOX, CAMERA, GRID, IMAGE_SIZE

NUM_CLASSES = 8
NUM_OBJECTS = 5
TRANSLATIONS = [(-0.2, -0.1, 0.9), (0.0, -0.12, 0.8), (0.2, -0.08, 1.0), (-0.1, 0.12, 0.85), (0.15, 0.1, 0.75)]


@pytest.fixture(scope="module")
def scene():
    """Five objects of five classes, 10 % of each object's cells corrupted with low confidence."""
    kp3d = np.stack([BOX * (1.0 + 0.1 * k) for k in range(NUM_CLASSES)])
    output, _ = painted_scene(kp3d, CAMERA, TRANSLATIONS, GRID, IMAGE_SIZE, noise_px=1.0, corrupt_fraction=0.1)
    return output, kp3d


@pytest.fixture(autouse=True, params=[None, 1], ids=["default-threads", "1-thread"])
def torch_threads(request):
    """Run with torch's default number of intra-op threads, then with one."""
    previous = torch.get_num_threads()
    torch.set_num_threads(request.param or previous)
    yield
    torch.set_num_threads(previous)


def record_per_object(benchmark) -> None:
    benchmark.extra_info["ms_per_object"] = benchmark.stats.stats.mean * 1e3 / NUM_OBJECTS


@pytest.mark.parametrize("strategy", ["NF", "HC", "B-10"])
def test_bench_fusion_per_object(benchmark, scene, strategy):
    output, kp3d = scene
    poses = benchmark(estimate_poses, output, kp3d, CAMERA, IMAGE_SIZE, strategy)
    assert len(poses[0]) == NUM_OBJECTS or strategy == "NF"  # NF fails where its cell is corrupted
    record_per_object(benchmark)


def test_bench_b10_selection_only_per_object(benchmark, scene):
    """Instances and B-10 candidates without RANSAC (the part the end-to-end mode reuses)."""
    output, kp3d = scene
    with torch.no_grad():
        corrs = benchmark(correspondences, output, kp3d, IMAGE_SIZE, "B-10")
    assert len(corrs[0]) == NUM_OBJECTS
    record_per_object(benchmark)


def test_bench_detection_only_per_object(benchmark, scene):
    """Instances alone: what every strategy shares when they are scored together."""
    output, _ = scene
    with torch.no_grad():
        instances = benchmark(detect_instances, output, IMAGE_SIZE)
    assert len(instances[0]) == NUM_OBJECTS
    record_per_object(benchmark)
