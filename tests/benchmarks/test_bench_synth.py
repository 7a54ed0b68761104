"""Synthetic image generation at 640 x 480 with 5 objects, next to the bare rendering time.

Each round handles the same 10 scenes:

- ``test_bench_render_bare``: :meth:`Renderer.render` of each composite scene (lit colour pass
  plus label/depth pass): the floor any generator pays;
- ``test_bench_synth_images``: :meth:`ImageMaker.write_many`, the generator as ``segpose synth``
  runs it: scene sampling, the same render, full silhouettes for ``visib_fract``, procedural
  background, compositing, JPEG and mask PNG encoding and atomic file writes, the CPU stage of
  one image overlapping the rendering of the next;
- ``test_bench_synth_images_serial``: the same work one image after the other (its CPU cost);
- ``test_bench_synth_split``: ``generate_split`` of 20 images end to end (adds the scene JSONs,
  manifest and resume bookkeeping).

The generator's overhead is everything beyond the bare render: ``synth / render_bare - 1``.
Every benchmark records ``images_per_s``; the pipelined one also records ``overhead`` and the
serial one ``serial_overhead``: the median, over 5 pairs of back-to-back bare and generator
rounds, of their time ratio minus one, so that both see the same load (other processes on a
shared machine move both means). Run with
``make bench``.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from e2e_segpose.synth.generate import ImageMaker, SynthSettings, generate_split

SCENES = 10
SETTINGS = SynthSettings(min_objects=5, max_objects=5)


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("bench-synth")


@pytest.fixture(scope="module")
def maker(objects, out_dir):
    maker = ImageMaker(SETTINGS, objects)
    list(maker.write_many(range(SCENES), out_dir))  # warm up: GL contexts of every atlas size, meshes
    yield maker
    maker.close()


@pytest.fixture(scope="module")
def scenes(maker):
    return [maker.scene(np.random.default_rng(SETTINGS.image_seed(i))) for i in range(SCENES)]


def _bare(maker, scenes):
    return [maker.renderer.render(s.objects_and_poses, SETTINGS.camera, s.lighting) for s in scenes]


def _pipelined(maker, out_dir):
    return list(maker.write_many(range(SCENES), out_dir))


def _serial(maker, out_dir):
    return [maker.write(i, out_dir) for i in range(SCENES)]


def _record(benchmark, images: int) -> None:
    benchmark.extra_info["images_per_s"] = images / benchmark.stats.stats.mean
    benchmark.extra_info["ms_per_image"] = 1e3 * benchmark.stats.stats.mean / images


def _alternating_overhead(maker, scenes, generate, rounds: int = 5) -> tuple[float, float, float]:
    """``(bare ms/image, generator ms/image, overhead)``, medians over alternating rounds."""
    bare, gen = [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        _bare(maker, scenes)
        t1 = time.perf_counter()
        generate()
        bare.append(t1 - t0)
        gen.append(time.perf_counter() - t1)
    ratio = float(np.median(np.array(gen) / np.array(bare)))
    return 1e3 * float(np.median(bare)) / SCENES, 1e3 * float(np.median(gen)) / SCENES, ratio - 1.0


def test_bench_render_bare(benchmark, maker, scenes):
    out = benchmark.pedantic(_bare, args=(maker, scenes), rounds=5, warmup_rounds=1)
    assert all(r.labels.shape == (480, 640) and r.labels.max() <= 4 for r in out)
    _record(benchmark, SCENES)


@pytest.mark.parametrize("mode", ["pipelined", "serial"])
def test_bench_synth_images(benchmark, maker, scenes, out_dir, mode):
    """``pipelined`` is how ``segpose synth`` runs (encoding overlaps rendering); ``serial`` one image at a time."""
    generate = _pipelined if mode == "pipelined" else _serial
    records = benchmark.pedantic(generate, args=(maker, out_dir), rounds=5, warmup_rounds=1)
    assert [len(r.gt) for r in records] == [5] * SCENES
    _record(benchmark, SCENES)
    bare, gen, overhead = _alternating_overhead(maker, scenes, lambda: generate(maker, out_dir))
    benchmark.extra_info.update(bare_ms_per_image=bare, synth_ms_per_image=gen, overhead=overhead)


def test_bench_synth_split(benchmark, objects, tmp_path_factory):
    def run():
        out = tmp_path_factory.mktemp("bench-split")
        return generate_split(out, SETTINGS, n=20, objects=objects, progress=False)

    result = benchmark.pedantic(run, rounds=2, warmup_rounds=0)
    assert result.generated == 20
    _record(benchmark, 20)
