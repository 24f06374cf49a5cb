"""The order in which a job's tiles are rendered: stratified over the image.

Workers lease a job's tiles by index (service/queue), so the index order is the render order.
Row-major order renders a whole band of the image first; when that band is sky and the rest is
glass, the first 30% of the tiles cost a tenth of the rest and every estimate of the remaining
time made from them is ten times too low. Here tiles are numbered by the bit-reversed Morton code
of their grid position instead: the first 4 tiles fall in the four quadrants, the first 16 in the
sixteen sub-quadrants, and so on, so the finished tiles are at every moment a spread-out sample
of the whole image (renderer/eta.py estimates the remaining time from them), and the live view shows
the whole picture early. Images do not depend on the order (pixels are seeded by position).
"""

from __future__ import annotations

from renderer.tiles import Tile


def _morton(x: int, y: int, bits: int) -> int:
    # the bits of x and y interleaved, x in the even positions
    code = 0
    for b in range(bits):
        code |= ((x >> b) & 1) << (2 * b) | ((y >> b) & 1) << (2 * b + 1)
    return code


def _reverse(v: int, nbits: int) -> int:
    out = 0
    for _ in range(nbits):
        out = (out << 1) | (v & 1)
        v >>= 1
    return out


def stratified(tiles: list[Tile]) -> list[Tile]:
    """Return `tiles` (row-major, as renderer.tiles.split_tiles gives them) renumbered 0..n-1 in render order.

    Parameters
    ----------
    tiles : list of Tile, row-major over a grid of equal tile sizes (edge tiles may be smaller)

    Returns
    -------
    list of Tile : the same rectangles, sorted and re-indexed so that any prefix is spread over the image
    """
    if len(tiles) <= 2:
        return [Tile(i, t.x0, t.y0, t.x1, t.y1) for i, t in enumerate(tiles)]
    xs = sorted({t.x0 for t in tiles})
    ys = sorted({t.y0 for t in tiles})
    col = {x: i for i, x in enumerate(xs)}
    row = {y: i for i, y in enumerate(ys)}
    bits = max(len(xs), len(ys)).bit_length()
    key = {id(t): _reverse(_morton(col[t.x0], row[t.y0], bits), 2 * bits) for t in tiles}
    ordered = sorted(tiles, key=lambda t: key[id(t)])
    return [Tile(i, t.x0, t.y0, t.x1, t.y1) for i, t in enumerate(ordered)]
