"""Surface-appearance kernels: image and procedural textures, texture mapping, bump mapping.

Entry points
------------
``compile_texture(model, resolver, path) -> CompiledTexture``
    Turn a scene texture model (``ImageTexture``, ``CheckerTexture``,
    ``NoiseTexture``, ``TurbulenceTexture``, ``WoodTexture``, ``MarbleTexture``) into an
    object with vectorised ``color(ctx)``, ``value(ctx)`` and
    ``height_derivatives(ctx)`` over a :class:`TextureContext` of n hits.
``compile_density(model)``
    A volume density model -> ``value_at(points)`` (see :mod:`.procedural`).

Submodules: :mod:`.noise` (lattice noise / turbulence / wood / marble kernels,
callable from numba), :mod:`.image` (MIP pyramid and filtered lookups; uv (0, 0)
is the image's bottom-left, v up), :mod:`.procedural`, :mod:`.mapping` (spherical,
cylindrical, planar uv), :mod:`.bump` (triangle dP/du, dP/dv and Blinn's perturbed
normal), :mod:`.kernels` (the whole texture stage of ``renderer.surface`` as one numba
loop over a packed table of a scene's textures; the modules above are its oracle).
"""

from __future__ import annotations

from renderer.assets import AssetError, AssetResolver
from renderer.imageio import ImageError

from .base import LUMA, CompiledTexture, TextureContext, ramp
from .image import ImageDecodes, ImageTextureData, compile_image
from .procedural import (
    MarbleTextureData,
    NoiseTextureData,
    ObjectCheckerData,
    TurbulenceTextureData,
    UVCheckerData,
    WoodTextureData,
    compile_density,
)


def compile_texture(model, resolver: AssetResolver | None, path: str,
                    decodes: ImageDecodes | None = None) -> CompiledTexture:
    """Return the compiled texture for a scene texture model.

    `path` is the model's JSON path (e.g. ``"textures.brick"``) used in error
    messages; bad image references and images beyond ``LIMITS["max_scene_texels"]`` raise
    :class:`AssetError`, unreadable images :class:`ImageError`, both naming `path`.
    `resolver` and `decodes` (one :class:`ImageDecodes` per scene compile, so each file
    is decoded once and the scene's texels are budgeted) are only used by image textures.
    """
    kind = getattr(model, "type", None)
    if kind == "image":
        if resolver is None:
            raise AssetError(f"{path}: an image texture needs an asset resolver")
        return compile_image(model, resolver, path, decodes)
    if kind == "checker":
        return UVCheckerData(model) if model.space == "uv" else ObjectCheckerData(model)
    if kind == "noise":
        return NoiseTextureData(model)
    if kind == "turbulence":
        return TurbulenceTextureData(model)
    if kind == "wood":
        return WoodTextureData(model)
    if kind == "marble":
        return MarbleTextureData(model)
    raise TypeError(f"{path}: unknown texture type {kind!r}")


__all__ = [
    "AssetError",
    "CompiledTexture",
    "ImageDecodes",
    "ImageError",
    "ImageTextureData",
    "LUMA",
    "TextureContext",
    "compile_density",
    "compile_texture",
    "ramp",
]
