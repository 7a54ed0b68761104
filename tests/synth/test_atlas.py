"""Atlas packing: pages hold their tiles without overlap, the smallest page is chosen, big boxes are cut."""

from __future__ import annotations

import numpy as np

from e2e_segpose.synth.atlas import ATLAS_SIDES, Tile, atlas_pages, page_size, shelf_pack


def _coverage(page, width: int, height: int) -> np.ndarray:
    """How many tiles cover each page pixel ``(height, width)``."""
    count = np.zeros((height, width), int)
    for tile, ax, ay in page:
        count[ay : ay + tile.h, ax : ax + tile.w] += 1
    return count


def test_shelf_pack_keeps_tiles_inside_and_apart(rng):
    tiles = [Tile(i, 0, 0, int(rng.integers(5, 40)), int(rng.integers(5, 40))) for i in range(30)]
    pages = shelf_pack(tiles, 64, 64)
    assert sorted(t.index for page in pages for t, _, _ in page) == list(range(30))
    for page in pages:
        assert all(ax + t.w <= 64 and ay + t.h <= 64 for t, ax, ay in page)
        assert _coverage(page, 64, 64).max() == 1


def test_atlas_pages_pick_the_smallest_side_holding_every_box():
    small = [Tile(i, 10 * i, 5, 30, 20) for i in range(4)]
    pages = atlas_pages(small)
    assert len(pages) == 1 and page_size(pages[0]) == (ATLAS_SIDES[0], ATLAS_SIDES[0])
    wide = [Tile(0, 0, 0, 300, 40), Tile(1, 0, 0, 100, 100)]
    pages = atlas_pages(wide)
    assert len(pages) == 1 and page_size(pages[0]) == (320, 320)
    assert atlas_pages([]) == []


def test_boxes_larger_than_a_fixed_page_are_cut_into_page_sized_tiles():
    box = Tile(3, -7, 4, 50, 45)
    pages = atlas_pages([box, Tile(1, 0, 0, 10, 10)], atlas_size=(24, 20))
    assert all(page_size(page, (24, 20)) == (24, 20) for page in pages)
    cut = [(t, ax, ay) for page in pages for t, ax, ay in page if t.index == 3]
    assert all(len(page) == 1 for page in pages if page[0][0].index == 3)  # each cut tile alone on its page
    assert all((ax, ay) == (0, 0) and t.w <= 24 and t.h <= 20 for t, ax, ay in cut)
    covered = np.zeros((box.h, box.w), int)  # the cut tiles cover the box exactly once
    for t, _, _ in cut:
        covered[t.y0 - box.y0 : t.y0 - box.y0 + t.h, t.x0 - box.x0 : t.x0 - box.x0 + t.w] += 1
    assert (covered == 1).all()
