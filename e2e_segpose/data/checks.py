"""Checks that images match the size a recipe (and its camera) expects."""

from __future__ import annotations

from collections.abc import Sequence

from e2e_segpose.data.sample import Sample

__all__ = ["check_image_size", "SizeCheckedSamples"]


def check_image_size(sample: Sample, expected: tuple[int, int]) -> Sample:
    """Return ``sample`` if its image is ``expected = (W, H)``, else raise ``ValueError`` naming it."""
    if sample.size != tuple(expected):
        raise ValueError(
            f"image scene {sample.scene_id} / im {sample.im_id} is {sample.size[0]}x{sample.size[1]}, but the recipe "
            f"expects {expected[0]}x{expected[1]} ([data] image_width / image_height)"
        )
    return sample


class SizeCheckedSamples(Sequence[Sample]):
    """The first ``limit`` samples of ``samples`` (all if ``None``), each checked by :func:`check_image_size`."""

    def __init__(self, samples: Sequence[Sample], expected: tuple[int, int], limit: int | None = None):
        if limit is not None and limit < 0:
            raise ValueError(f"limit (--max-images) must be >= 0, got {limit}")
        self.samples = samples
        self.expected = expected
        self.length = len(samples) if limit is None else min(limit, len(samples))

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> Sample:  # type: ignore[override]
        if not -self.length <= index < self.length:
            raise IndexError(index)
        return check_image_size(self.samples[index % self.length], self.expected)
