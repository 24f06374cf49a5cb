"""Writes scenes/gallery/progressive-passes.png: a progressive render of translucency after each pass.

`.venv/bin/python scenes/gallery/make_passes.py [--width 256] [--out PATH]`.  The scene is scenes/translucency.json in
progressive mode; each frame is the whole image after one more pass over every tile, as the service's
passes show it in the browser (pass 0 one sample a pixel everywhere, pass 1 the rest of the first pass, each
later pass refining the pixels whose error estimate is still above target), and the last frame is the final
image, the one-shot render's.
Under each frame, the rays-per-pixel heatmap of that pass.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--target-error", type=float, default=0.01)
    ap.add_argument("--frames", type=int, default=5, help="most frames: pass 0, evenly chosen later passes, the last")
    ap.add_argument("--out", default=str(Path(__file__).with_name("progressive-passes.png")))
    args = ap.parse_args(argv)

    from PIL import Image

    from renderer import render as R
    from renderer.assets import AssetResolver
    from renderer.compile import get_compiled
    from renderer.film import Film, heatmap_palette
    from renderer.imageio import to_srgb8
    from renderer.scene import parse_scene
    from renderer.tiles import split_tiles

    render_pass = getattr(R, "render_pass", None)
    if render_pass is None:  # it may live beside render_tiles
        from renderer.tilerender import render_pass

    doc = json.loads((ROOT / "scenes" / "translucency.json").read_text())
    w0, h0 = doc["image"]["width"], doc["image"]["height"]
    doc["image"] = {"width": args.width, "height": round(args.width * h0 / w0)}
    doc["sampling"] = {"mode": "progressive", "target_error": args.target_error, "max_spp": 64,
                       "seed": doc["sampling"].get("seed", 0)}
    scene = parse_scene(doc)
    compiled = get_compiled(scene, AssetResolver(base_dir=ROOT / "scenes"))
    tiles = split_tiles(compiled.width, compiled.height, 32)
    states = [None] * len(tiles)
    more = [True] * len(tiles)
    film = Film(compiled.width, compiled.height)
    frames = []  # (pass, srgb8, heatmap)
    p = 0
    while any(more):
        todo = [i for i, m in enumerate(more) if m]
        for i, pr in zip(todo, render_pass(compiled, [tiles[i] for i in todo], [states[i] for i in todo])):
            film.add(pr.result)
            states[i], more[i] = pr.state, pr.more
        frames.append((p, to_srgb8(film.rgb), heatmap_palette(film.samples, film.capped, 64)))
        print(f"pass {p}: {len(todo)} tiles refined, {int(film.samples.sum()) / film.samples.size:.2f} spp",
              flush=True)
        p += 1
    keep = sorted({0, len(frames) - 1} | {round(k * (len(frames) - 1) / (args.frames - 1))
                                          for k in range(args.frames)})
    chosen = [frames[k] for k in keep]
    h, w = compiled.height, compiled.width
    gap = 4
    strip = np.full((2 * h + gap, len(chosen) * (w + gap) - gap, 3), 255, np.uint8)
    for k, (_, img, heat) in enumerate(chosen):
        x = k * (w + gap)
        strip[:h, x:x + w] = img[..., :3]
        strip[h + gap:, x:x + w] = np.asarray(heat)[..., :3]
    Image.fromarray(strip).save(args.out, optimize=True)
    print(f"{args.out}: passes {[f[0] for f in chosen]} of {len(frames)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
