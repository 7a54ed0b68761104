"""Packing silhouette boxes into atlas pages, so that one render pass draws many objects.

:meth:`e2e_segpose.synth.render.Renderer.silhouettes` renders each object's full silhouette
into a slot of a small square page rather than into a full frame of its own, since a pass costs
about its pixel count. This module only lays the boxes out (no GL): :func:`atlas_pages` picks
the smallest page of :data:`ATLAS_SIDES` that holds every box and shelf-packs them into it,
and :func:`page_size` gives the page a layout needs.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ATLAS_SIDES", "Placement", "Tile", "atlas_pages", "page_size", "shelf_pack"]

ATLAS_SIDES = (128, 192, 256, 320, 384, 448, 512)
"""Sides of the square atlas pages (one pooled GL context each); the smallest that holds all
silhouette boxes on one page is used, since a pass costs about its pixel count."""


@dataclass(frozen=True)
class Tile:
    """A rectangle ``[x0, x0 + w) x [y0, y0 + h)`` of one object's image-plane silhouette box."""

    index: int
    x0: int
    y0: int
    w: int
    h: int


Placement = tuple[Tile, int, int]
"""``(tile, ax, ay)``: a tile drawn with its top-left corner at page pixel ``(ax, ay)``."""


def shelf_pack(tiles: list[Tile], width: int, height: int) -> list[list[Placement]]:
    """Pack tiles (each at most ``width x height``) into pages; returns ``(tile, ax, ay)`` per page.

    Tallest first, left to right on shelves, a new page when a shelf does not fit.
    """
    pages: list[list[Placement]] = []
    x = y = shelf = 0
    for tile in sorted(tiles, key=lambda tl: (-tl.h, tl.index)):
        if pages and x + tile.w > width:
            x, y, shelf = 0, y + shelf, 0
        if not pages or y + tile.h > height:
            pages.append([])
            x = y = shelf = 0
        pages[-1].append((tile, x, y))
        x += tile.w
        shelf = max(shelf, tile.h)
    return pages


def atlas_pages(tiles: list[Tile], atlas_size: tuple[int, int] | None = None) -> list[list[Placement]]:
    """Lay tiles out on atlas pages: one page of the smallest side that holds them all, else
    several of the largest; a box larger than that page is cut into page-sized tiles, each
    alone on its page (the object drawn for one tile spills over the rest of its page).

    Args:
        tiles: the boxes to draw.
        atlas_size: fixed ``(width, height)`` of every page; ``None`` chooses among the square
            pages of :data:`ATLAS_SIDES`.
    """
    if not tiles:
        return []
    if atlas_size is not None:
        sides = [atlas_size]
    else:
        sides = [(s, s) for s in ATLAS_SIDES]
    for aw, ah in sides:
        if all(t.w <= aw and t.h <= ah for t in tiles):
            pages = shelf_pack(tiles, aw, ah)
            if len(pages) == 1:
                return pages
    aw, ah = sides[-1]
    fits = [t for t in tiles if t.w <= aw and t.h <= ah]
    alone = [
        [(Tile(t.index, t.x0 + dx, t.y0 + dy, min(aw, t.w - dx), min(ah, t.h - dy)), 0, 0)]
        for t in tiles
        if not (t.w <= aw and t.h <= ah)
        for dy in range(0, t.h, ah)
        for dx in range(0, t.w, aw)
    ]
    return shelf_pack(fits, aw, ah) + alone


def page_size(page: list[Placement], atlas_size: tuple[int, int] | None = None) -> tuple[int, int]:
    """The fixed ``atlas_size``, or the smallest square side of :data:`ATLAS_SIDES` covering the page's layout."""
    if atlas_size is not None:
        return atlas_size
    extent = max(max(ax + t.w, ay + t.h) for t, ax, ay in page)
    return next((s, s) for s in ATLAS_SIDES if s >= extent)
