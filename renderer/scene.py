"""The scene model: the JSON contract of Tessera.

One set of pydantic models validates HTTP bodies, is what a job stores and a
worker receives (as JSON), is exported as JSON Schema, and is what
:mod:`renderer.compile` consumes.  Conventions: right-handed, y up, linear RGB
floats, angles in degrees, sRGB only at 8-bit output.

Numbers are strict: a JSON number where a number belongs (an integer where an integer
belongs), never a string or a boolean (``"fov": "40"`` is rejected as ``camera.fov: must be a
number, not the string '40'``); booleans are ``true``/``false`` only.
Every number is finite and bounded by the limits in :data:`LIMITS`; every
reference (material, texture) is resolved at validation time, and every error
names the JSON path of the offending value, e.g.
``objects[2].material: unknown material 'gold' (defined: glass, white)``.
"""

# No `from __future__ import annotations` here: pydantic would compile every annotation string back into a
# type when it builds the models, which every process pays at start-up (bench/HISTORY.md, section kernels,
# "process start-up pieces").
import functools
import hashlib
import json
import re
import weakref
from typing import Annotated, Any, Literal, Union

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    Strict,
    ValidationError,
    field_validator,
    model_validator,
)

# Documented limits.  They are part of the API: a scene beyond them is rejected
# with a message that names the field and the limit.
LIMITS = {
    "max_image_side": 16384,
    "max_pixels": 4096 * 4096,
    "max_ray_depth": 16,
    "max_adaptive_depth": 4,  # at most 4**(4+1) = 1024 camera rays per pixel
    "max_spp": 1024,
    "max_objects": 10_000,  # analytic objects + meshes + volumes
    "max_triangles": 5_000_000,  # over all meshes
    # texels over a scene's distinct decoded images (one 8192x8192 image, the largest read_image takes);
    # checked from each file's header before its pixels are decoded
    "max_scene_texels": 8192 * 8192,
    "max_vertices": 5_000_000,
    "max_lights": 64,
    "max_area_samples": 256,
    "max_lobe_samples": 64,
    "max_materials": 1024,
    "max_textures": 256,
    "max_coordinate": 1e9,
    "max_color": 1e4,
    "max_shininess": 1e7,
}

# A vertex index of a mesh triangle.
Index = Annotated[int, Strict()]

_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]{0,63}$")

Coord = Annotated[
    float,
    Strict(),
    Field(allow_inf_nan=False, ge=-LIMITS["max_coordinate"], le=LIMITS["max_coordinate"]),
]
Positive = Annotated[float, Strict(), Field(allow_inf_nan=False, gt=0, le=LIMITS["max_coordinate"])]
Unit = Annotated[float, Strict(), Field(allow_inf_nan=False, ge=0, le=1)]
Channel = Annotated[float, Strict(), Field(allow_inf_nan=False, ge=0, le=LIMITS["max_color"])]
Vec3 = tuple[Coord, Coord, Coord]
Vec2 = tuple[Coord, Coord]
Color = tuple[Channel, Channel, Channel]


def _as_rgb(value: Any) -> Any:
    # A bare number is a grey colour: 0.9 -> (0.9, 0.9, 0.9).
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return (value, value, value)
    return value


class Model(BaseModel):
    """Base of every scene model: unknown keys are errors, models are frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True)


# --------------------------------------------------------------------------- transforms


class Transform(Model):
    """Scale, then rotate (degrees about x, then y, then z), then translate."""

    scale: Annotated[Union[tuple[Positive, Positive, Positive], Positive],
                     Field(description="per-axis scale, or one number for all axes")] = (1.0, 1.0, 1.0)
    rotate: Annotated[Vec3, Field(description="Euler angles in degrees, applied x then y then z")] = (0.0, 0.0, 0.0)
    translate: Vec3 = (0.0, 0.0, 0.0)

    @field_validator("scale", mode="before")
    @classmethod
    def _uniform_scale(cls, v: Any) -> Any:
        return _as_rgb(v)


# --------------------------------------------------------------------------- textures


class TextureBase(Model):
    transform: Transform | None = Field(
        default=None, description="places a solid texture in object space (procedural types)"
    )


class ImageTexture(TextureBase):
    """An image looked up by (u, v).  8-bit images are sRGB and linearised; float images are linear."""

    type: Literal["image"]
    asset: str | None = Field(default=None, description="content id 'sha256:<hex>' from POST /v1/assets")
    data: str | None = Field(default=None, description="a data: URI holding the encoded image")
    file: str | None = Field(default=None, description="a path relative to the scene file (CLI only)")
    filter: Literal["nearest", "bilinear", "trilinear"] = "trilinear"
    wrap: Literal["repeat", "clamp", "mirror"] = "repeat"
    scale: Vec2 = (1.0, 1.0)
    offset: Vec2 = (0.0, 0.0)

    @model_validator(mode="after")
    def _one_source(self) -> "ImageTexture":
        _check_one_source(self)
        return self


class CheckerTexture(TextureBase):
    """Two colours alternating on a grid of `frequency` squares per unit (uv or object space)."""

    type: Literal["checker"]
    colors: tuple[Color, Color] = ((0.9, 0.9, 0.9), (0.1, 0.1, 0.1))
    frequency: Positive = 8.0
    space: Literal["uv", "object"] = "uv"


class NoiseTexture(TextureBase):
    """Gradient noise in object space, remapped from [-1, 1] to a ramp between two colours."""

    type: Literal["noise"]
    colors: tuple[Color, Color] = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    frequency: Positive = 1.0
    seed: Annotated[int, Strict(), Field(ge=0, lt=2**31)] = 0


class TurbulenceTexture(TextureBase):
    """sum_i |noise(lambda^i p)| * omega^i over `octaves`, ramped between two colours."""

    type: Literal["turbulence"]
    colors: tuple[Color, Color] = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    frequency: Positive = 1.0
    octaves: Annotated[int, Strict(), Field(ge=1, le=12)] = 6
    lambda_: Annotated[float, Strict(), Field(alias="lambda", ge=1.01, le=8.0, allow_inf_nan=False)] = 2.0
    omega: Annotated[float, Strict(), Field(ge=0.01, le=1.0, allow_inf_nan=False)] = 0.5
    seed: Annotated[int, Strict(), Field(ge=0, lt=2**31)] = 0

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


class WoodTexture(TextureBase):
    """Rings: sin() of the distance to the grain axis (object y) perturbed by turbulence."""

    type: Literal["wood"]
    colors: tuple[Color, Color] = ((0.72, 0.48, 0.26), (0.36, 0.19, 0.08))
    ring_frequency: Annotated[float, Strict(), Field(gt=0, le=1e4, allow_inf_nan=False, description="rings per unit")] = 6.0
    turbulence: Annotated[float, Strict(), Field(ge=0, le=100, allow_inf_nan=False)] = 0.8
    frequency: Positive = 2.0
    octaves: Annotated[int, Strict(), Field(ge=1, le=12)] = 5
    seed: Annotated[int, Strict(), Field(ge=0, lt=2**31)] = 0


class MarbleTexture(TextureBase):
    """Veins: sin() of the x coordinate plus turbulence."""

    type: Literal["marble"]
    colors: tuple[Color, Color] = ((0.92, 0.92, 0.9), (0.25, 0.25, 0.3))
    vein_frequency: Annotated[float, Strict(), Field(gt=0, le=1e4, allow_inf_nan=False)] = 4.0
    turbulence: Annotated[float, Strict(), Field(ge=0, le=100, allow_inf_nan=False)] = 4.0
    frequency: Positive = 1.0
    octaves: Annotated[int, Strict(), Field(ge=1, le=12)] = 6
    seed: Annotated[int, Strict(), Field(ge=0, lt=2**31)] = 0


Texture = Annotated[
    Union[ImageTexture, CheckerTexture, NoiseTexture, TurbulenceTexture, WoodTexture, MarbleTexture],
    Field(discriminator="type"),
]

TextureName = Annotated[str, Field(pattern=_NAME_RE.pattern, description="name of an entry in `textures`")]
# A material colour is a triple, a bare number (a grey: 0.9 -> (0.9, 0.9, 0.9)) or a texture
# name.  The `before` validators expand numbers, so models always hold triples; the union
# documents the number in the JSON Schema.
ColorOrTexture = Union[Color, Channel, TextureName]


# --------------------------------------------------------------------------- materials


class Lobe(Model):
    """A Phong cos^n lobe around the ideal reflected / refracted direction."""

    exponent: Annotated[float, Strict(), Field(ge=0, le=1e7, allow_inf_nan=False)] = 128.0
    samples: Annotated[int, Strict(), Field(ge=1, le=LIMITS["max_lobe_samples"], description="lobe rays at the first hit (a translucent lobe: also where a ray that entered there leaves)")] = 4


class Bump(Model):
    """Bump map: the texture's intensity is the height; `scale` multiplies the slope."""

    texture: TextureName
    scale: Annotated[float, Strict(), Field(ge=-1e3, le=1e3, allow_inf_nan=False)] = 1.0


class Material(Model):
    """The classic model: emissive + ambient*diffuse + lights*(diffuse N.L + specular (R.V)^n) + reflect*Lr + transmit*Lt."""

    diffuse: ColorOrTexture = (0.8, 0.8, 0.8)
    specular: ColorOrTexture = (0.0, 0.0, 0.0)
    shininess: Annotated[float, Strict(), Field(ge=0, le=LIMITS["max_shininess"], allow_inf_nan=False)] = 20.0
    emissive: ColorOrTexture = (0.0, 0.0, 0.0)
    reflect: ColorOrTexture = (0.0, 0.0, 0.0)
    transmit: ColorOrTexture = (0.0, 0.0, 0.0)
    ior: Annotated[float, Strict(), Field(ge=0.1, le=10.0, allow_inf_nan=False)] = 1.5
    glossy: Lobe | None = None
    translucent: Lobe | None = None
    bump: Bump | None = None

    @field_validator("diffuse", "specular", "emissive", "reflect", "transmit", mode="before")
    @classmethod
    def _grey(cls, v: Any) -> Any:
        return _as_rgb(v)

    @field_validator("reflect", "transmit")
    @classmethod
    def _coefficient(cls, v: Any) -> Any:
        if isinstance(v, tuple) and any(c > 1.0 for c in v):
            raise ValueError("reflect/transmit coefficients must be at most 1")
        return v


# --------------------------------------------------------------------------- objects

Mapping = Literal["uv", "spherical", "planar", "cylindrical"]
MaterialName = Annotated[str, Field(pattern=_NAME_RE.pattern, description="name of an entry in `materials`")]


class ObjectBase(Model):
    material: MaterialName
    mapping: Mapping | None = Field(
        default=None, description="texture mapping; spheres default to spherical, meshes with uvs to uv"
    )
    name: str | None = Field(default=None, max_length=128)


class SphereShape(Model):
    """A sphere: the geometry of sphere objects, spherical volume bounds and spherical area lights."""

    type: Literal["sphere"]
    center: Vec3
    radius: Positive


class BoxShape(Model):
    """An axis-aligned box: the geometry of box objects and box volume bounds."""

    type: Literal["box"]
    min: Vec3
    max: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> "BoxShape":
        _check_box(self.min, self.max)
        return self


class Sphere(ObjectBase, SphereShape):
    """A sphere with a material."""


class Plane(ObjectBase):
    type: Literal["plane"]
    point: Vec3
    normal: Vec3

    @field_validator("normal")
    @classmethod
    def _nonzero(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if sum(c * c for c in v) <= 1e-24:
            raise ValueError("normal must not be the zero vector")
        return v


class Box(ObjectBase, BoxShape):
    """An axis-aligned box with a material."""


class Mesh(ObjectBase):
    """Triangles given inline, as an OBJ `file` (CLI), `asset` id or `data:` URI."""

    type: Literal["mesh"]
    vertices: list[Vec3] | None = Field(default=None, max_length=LIMITS["max_vertices"])
    triangles: list[tuple[Index, Index, Index]] | None = Field(default=None, max_length=LIMITS["max_triangles"])
    normals: list[Vec3] | None = Field(default=None, max_length=LIMITS["max_vertices"])
    uvs: list[Vec2] | None = Field(default=None, max_length=LIMITS["max_vertices"])
    file: str | None = None
    asset: str | None = None
    data: str | None = None
    transform: Transform | None = None
    smooth: StrictBool = Field(default=True, description="interpolate normals (computed when absent)")

    @model_validator(mode="after")
    def _consistent(self) -> "Mesh":
        inline = self.vertices is not None or self.triangles is not None
        external = [s for s in (self.file, self.asset, self.data) if s is not None]
        if inline and external:
            raise ValueError("give either vertices/triangles or one of file/asset/data, not both")
        if not inline:
            _check_one_source(self)
            return self
        if self.vertices is None or self.triangles is None:
            raise ValueError("an inline mesh needs both vertices and triangles")
        n = len(self.vertices)
        for i, tri in enumerate(self.triangles):
            if any(k < 0 or k >= n for k in tri):
                raise ValueError(f"triangles[{i}] indexes a vertex outside 0..{n - 1}")
        for field in ("normals", "uvs"):
            arr = getattr(self, field)
            if arr is not None and len(arr) != n:
                raise ValueError(f"{field} must have one entry per vertex ({n}), got {len(arr)}")
        return self


class ConstantDensity(Model):
    type: Literal["constant"]
    value: Annotated[float, Strict(), Field(ge=0, le=1e4, allow_inf_nan=False)] = 1.0


class NoiseDensity(Model):
    type: Literal["noise"]
    frequency: Positive = 1.0
    seed: Annotated[int, Strict(), Field(ge=0, lt=2**31)] = 0
    transform: Transform | None = None


class TurbulenceDensity(Model):
    type: Literal["turbulence"]
    frequency: Positive = 1.0
    octaves: Annotated[int, Strict(), Field(ge=1, le=12)] = 6
    lambda_: Annotated[float, Strict(), Field(alias="lambda", ge=1.01, le=8.0, allow_inf_nan=False)] = 2.0
    omega: Annotated[float, Strict(), Field(ge=0.01, le=1.0, allow_inf_nan=False)] = 0.5
    seed: Annotated[int, Strict(), Field(ge=0, lt=2**31)] = 0
    transform: Transform | None = None

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


Density = Annotated[Union[ConstantDensity, NoiseDensity, TurbulenceDensity], Field(discriminator="type")]


class Volume(Model):
    """A participating medium ray-marched inside its bounding shape and composited with OVER."""

    type: Literal["volume"]
    shape: Annotated[Union[SphereShape, BoxShape], Field(discriminator="type")]
    density: Density | TextureName = ConstantDensity(type="constant", value=1.0)
    density_scale: Annotated[float, Strict(), Field(ge=0, le=1.0, allow_inf_nan=False)] = 0.06
    density_offset: Annotated[float, Strict(), Field(ge=0, le=1e4, allow_inf_nan=False,
                                           description="subtracted from f(X) (clamped at 0): wisps instead of fog")] = 0.0
    falloff: Literal["none", "smooth"] = Field(
        default="none", description="smooth: density fades to 0 at the bounding shape (1 - (r/R)^2)")
    step: Annotated[float, Strict(), Field(ge=1e-4, le=1e3, allow_inf_nan=False)] = 0.01
    emission: Color | None = Field(default=None, description="colour of the medium; default: the material's emissive")
    absorption: Color | None = Field(default=None, description="optional per-channel scale of opacity")
    material: MaterialName | None = Field(default=None, description="colour of the medium when emission is not set: this material's emissive colour")
    name: str | None = Field(default=None, max_length=128)


Object = Annotated[Union[Sphere, Plane, Box, Mesh, Volume], Field(discriminator="type")]


# --------------------------------------------------------------------------- lights


class PointLight(Model):
    type: Literal["point"]
    position: Vec3
    color: Color = (1.0, 1.0, 1.0)
    falloff: Literal["none", "inverse_square"] = "none"


class DirectionalLight(Model):
    type: Literal["directional"]
    direction: Annotated[Vec3, Field(description="the direction the light travels")]
    color: Color = (1.0, 1.0, 1.0)

    @field_validator("direction")
    @classmethod
    def _nonzero(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if sum(c * c for c in v) <= 1e-24:
            raise ValueError("direction must not be the zero vector")
        return v


class AreaLight(Model):
    """A spherical light: soft shadows from `samples` stratified points on its visible cap."""

    type: Literal["area"]
    shape: SphereShape
    color: Color = (1.0, 1.0, 1.0)
    samples: Annotated[int, Strict(), Field(ge=1, le=LIMITS["max_area_samples"])] = 16
    falloff: Literal["none", "inverse_square"] = "none"


Light = Annotated[Union[PointLight, DirectionalLight, AreaLight], Field(discriminator="type")]


# --------------------------------------------------------------------------- camera, image, sampling


class ImageSpec(Model):
    width: Annotated[int, Strict(), Field(ge=1, le=LIMITS["max_image_side"])] = 640
    height: Annotated[int, Strict(), Field(ge=1, le=LIMITS["max_image_side"])] = 480
    denoise: StrictBool = Field(default=False, description="denoise the finished image once with Open Image Denoise, "
                                "guided by albedo and normals and blended with the raw image by its per-pixel error "
                                "estimate (renderer/denoise.py); the raw render is kept beside it. `tessera render` "
                                "and the service honour it; their own denoise option (--denoise / --no-denoise, a "
                                "job's `denoise`), when given, overrides it")

    @model_validator(mode="after")
    def _pixels(self) -> "ImageSpec":
        if self.width * self.height > LIMITS["max_pixels"]:
            raise ValueError(
                f"width*height = {self.width * self.height} exceeds the limit of {LIMITS['max_pixels']} pixels"
            )
        return self


class Camera(Model):
    position: Vec3 = (0.0, 0.0, 5.0)
    look_at: Vec3 = (0.0, 0.0, 0.0)
    up: Vec3 = (0.0, 1.0, 0.0)
    fov: Annotated[float, Strict(), Field(gt=0, lt=180, allow_inf_nan=False, description="vertical field of view, degrees")] = 40.0
    aperture: Annotated[float, Strict(), Field(ge=0, le=1e6, allow_inf_nan=False, description="lens radius; 0 = pinhole")] = 0.0
    focus_distance: Annotated[float, Strict(), Field(gt=0, le=LIMITS["max_coordinate"], allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _frame(self) -> "Camera":
        d = [a - b for a, b in zip(self.look_at, self.position)]
        dd = sum(c * c for c in d)
        if dd <= 1e-24:
            raise ValueError("look_at must differ from position")
        uu = sum(c * c for c in self.up)
        cross = (
            d[1] * self.up[2] - d[2] * self.up[1],
            d[2] * self.up[0] - d[0] * self.up[2],
            d[0] * self.up[1] - d[1] * self.up[0],
        )
        if sum(c * c for c in cross) <= 1e-12 * dd * max(uu, 1e-300):
            raise ValueError("up must not be parallel to the viewing direction")
        return self


Threshold = Annotated[float, Strict(), Field(gt=0, le=1e3, allow_inf_nan=False)]


class Sampling(Model):
    """Pixel sampling.

    ``uniform``: `spp` samples per pixel.  ``adaptive``: 4 stratified samples per pixel (its quadrants),
    quadrants split while their contrast is high.  ``progressive``: `min_spp` samples per pixel (default one);
    pixels that differ from their neighbours by more than `threshold` get at least four (one per quadrant);
    then every pixel whose estimated error exceeds `target_error`, and every neighbour of such a pixel,
    doubles its samples, up to `max_spp` (renderer/progressive.py).
    """

    mode: Literal["adaptive", "uniform", "progressive"] = Field(
        default="progressive", description="progressive (the default): of the modes and settings measured, the one "
        "that reaches a given display error on every seed scene soonest (bench/RESULTS.md, section defaults); "
        "adaptive: the classic quadrant scheme (what `tessera demo` draws its images with); uniform: a fixed count")
    spp: Annotated[int, Strict(), Field(ge=1, le=LIMITS["max_spp"], description="uniform mode: samples per pixel")] = 4
    target_error: Annotated[float, Strict(), Field(
        gt=0, le=1, allow_inf_nan=False,
        description="progressive mode: stop refining a pixel once the expected error of its displayed (sRGB) "
        "colour, worst channel, is below this (0..1 display range; 0.004 is about one 8-bit level); a pixel next "
        "to one whose first sample is above it takes two samples at least. The estimate compares the pixel's "
        "mean with the mean of its first half of samples, which respects their stratification. The default is the "
        "loosest measured target at which every seed scene met the FLIP goal of bench/RESULTS.md, section defaults; "
        "a simpler scene meets it at a looser target")] = 0.007
    max_spp: Annotated[int, Strict(), Field(ge=1, le=LIMITS["max_spp"], description="progressive mode: most samples per pixel")] = 64
    min_spp: Annotated[int, Strict(), Field(
        ge=1, le=LIMITS["max_spp"],
        description="progressive mode: fewest samples per pixel (1: the cheap one-sample first pass; 4: every pixel "
        "starts with one sample per quadrant, which FLIP rewards where the noise is below an 8-bit level but "
        "spread over the whole image); at most max_spp")] = 1
    max_depth: Annotated[
        int, Strict(), Field(ge=0, le=LIMITS["max_adaptive_depth"], description="adaptive mode: subdivision levels")
    ] = 2
    threshold: Union[tuple[Threshold, Threshold, Threshold], Threshold] = Field(
        default=(0.4, 0.3, 0.6), description="contrast threshold per channel (or one for all)")
    contrast: Literal["mitchell", "sum"] = Field(
        default="mitchell", description="mitchell: per-channel (max-min)/(max+min); sum: POV-style sum of |differences|"
    )
    seed: Annotated[int, Strict(), Field(ge=0, lt=2**63)] = 0
    jitter: StrictBool = Field(default=True, description="jitter samples inside their strata (false: stratum centres)")
    lobe_sampling: Literal["importance", "cone_jitter", "seed"] = Field(
        default="importance",
        description="glossy / translucent lobe rays. importance: directions drawn with density cos^n about the "
        "ideal direction, each weighted 1/count. cone_jitter: the classic scheme, rays jittered over a disk of "
        "radius 1/lobe_scale about the ideal direction (a cone of half-angle atan(1/lobe_scale)), each weighted "
        "by cos^n and the weights normalised to sum to one (docs/origins.md). seed: deprecated alias of "
        "cone_jitter, read as cone_jitter")
    lobe_scale: Annotated[float, Strict(), Field(
        ge=0.1, le=1e3, allow_inf_nan=False,
        description="cone_jitter lobes: the jitter disk has radius 1/lobe_scale (3.25: about 17 degrees)")] = 3.25
    sequence: Literal["sobol", "random"] = Field(
        default="sobol", description="sobol: film, lens, area-light and first-hit lobe samples from each pixel's "
        "Owen-scrambled Sobol sequences (stratified over all its samples); random: independent hashes")
    film_noise: Literal["auto", "blue", "white"] = Field(
        default="auto", description="with sequence sobol, uniform and progressive modes: blue: each pixel's film and "
        "lens sequences are shifted so their first sample follows a blue-noise mask (renderer/bluenoise.py), so one "
        "sample per pixel leaves a high-frequency error that looks finer (lower FLIP for the same RMSE, most with "
        "depth of field); from 4 spp on, the pixel's own strata already spread its error and the mask no longer "
        "lowers FLIP (bench/RESULTS.md, section bluenoise); white: each pixel's first sample independent of its "
        "neighbours'; auto: blue where "
        "pixels may keep one or two samples (uniform spp, or progressive min_spp, at most 2), white otherwise")

    @field_validator("threshold", mode="before")
    @classmethod
    def _grey(cls, v: Any) -> Any:
        return _as_rgb(v)

    @model_validator(mode="after")
    def _spp_range(self) -> "Sampling":
        if self.min_spp > self.max_spp:
            raise ValueError(f"min_spp ({self.min_spp}) must be at most max_spp ({self.max_spp})")
        return self

    @field_validator("lobe_sampling")
    @classmethod
    def _canonical_lobe_mode(cls, v: str) -> str:
        # returns the canonical mode name: the deprecated alias "seed" is "cone_jitter" (same rays, same weights)
        return "cone_jitter" if v == "seed" else v


class Scene(Model):
    """A whole scene: what `POST /v1/jobs` takes and `tessera render` reads."""

    image: ImageSpec = ImageSpec()
    camera: Camera = Camera()
    background: Color = (0.0, 0.0, 0.0)
    ambient: Color = (0.0, 0.0, 0.0)
    max_depth: Annotated[int, Strict(), Field(ge=0, le=LIMITS["max_ray_depth"], description="ray tree depth")] = 6
    min_weight: Annotated[
        float, Strict(), Field(ge=0, le=1, allow_inf_nan=False, description="prune rays whose throughput falls below this")
    ] = 1e-3
    sampling: Sampling = Sampling()
    volume_shadows: StrictBool = Field(default=True, description="shadow rays are attenuated by volumes")
    textures: dict[str, Texture] = Field(default_factory=dict, max_length=LIMITS["max_textures"])
    materials: dict[str, Material] = Field(default_factory=dict, max_length=LIMITS["max_materials"])
    lights: list[Light] = Field(default_factory=list, max_length=LIMITS["max_lights"])
    objects: list[Object] = Field(default_factory=list, max_length=LIMITS["max_objects"])

    @model_validator(mode="after")
    def _references(self) -> "Scene":
        errors: list[str] = []
        for kind, names in (("texture", self.textures), ("material", self.materials)):
            for name in names:
                if not _NAME_RE.match(name):
                    errors.append(f"{kind}s.{name}: names are 1-64 characters of letters, digits, _ . -")
        tex_names = sorted(self.textures)
        mat_names = sorted(self.materials)

        def need(kind: str, path: str, name: str | None, pool: list[str]) -> None:
            if name is not None and name not in pool:
                defined = ", ".join(pool) if pool else "none"
                errors.append(f"{path}: unknown {kind} '{name}' (defined: {defined})")

        for mname, mat in self.materials.items():
            for field in ("diffuse", "specular", "emissive", "reflect", "transmit"):
                value = getattr(mat, field)
                if isinstance(value, str):
                    need("texture", f"materials.{mname}.{field}", value, tex_names)
            if mat.bump is not None:
                need("texture", f"materials.{mname}.bump.texture", mat.bump.texture, tex_names)
        triangles = 0
        for i, obj in enumerate(self.objects):
            need("material", f"objects[{i}].material", getattr(obj, "material", None), mat_names)
            if isinstance(obj, Volume) and isinstance(obj.density, str):
                need("texture", f"objects[{i}].density", obj.density, tex_names)
            if isinstance(obj, Mesh) and obj.triangles is not None:
                triangles += len(obj.triangles)
        if triangles > LIMITS["max_triangles"]:
            errors.append(f"objects: {triangles} triangles exceed the limit of {LIMITS['max_triangles']}")
        if errors:
            raise ValueError("; ".join(errors))
        return self

    def content_hash(self) -> str:
        """Return a stable sha256 hex digest of the canonical JSON of this scene.

        Computed once per Scene object (models are frozen, and nothing edits a scene's lists in place):
        it keys the compiled-scene cache at every render call and every service batch, and for a scene
        with large inline meshes the canonical JSON grows with the triangles until it costs more than the
        batch's render.
        """
        key = id(self)
        digest = _CONTENT_HASHES.get(key)
        if digest is None:
            digest = hashlib.sha256(canonical_json(self).encode()).hexdigest()
            _CONTENT_HASHES[key] = digest
            weakref.finalize(self, _CONTENT_HASHES.pop, key, None)  # before the id can be reused
        return digest


# Scene.content_hash of every live Scene object, by id
_CONTENT_HASHES: dict[int, str] = {}


def _check_box(lo: tuple[float, ...], hi: tuple[float, ...]) -> None:
    if any(a >= b for a, b in zip(lo, hi)):
        raise ValueError("box min must be smaller than max on every axis")


def _check_one_source(model: Any) -> None:
    sources = [s for s in ("file", "asset", "data") if getattr(model, s) is not None]
    if len(sources) != 1:
        raise ValueError("give exactly one of file, asset or data")
    if model.asset is not None and not re.fullmatch(r"sha256:[0-9a-f]{64}", model.asset):
        raise ValueError("asset must be a content id 'sha256:<64 hex digits>'")
    if model.data is not None and not model.data.startswith("data:"):
        raise ValueError("data must be a data: URI")
    if model.file is not None:
        f = model.file
        if f.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", f) or ".." in re.split(r"[\\/]", f) or "\0" in f:
            raise ValueError("file must be a relative path inside the scene's folder (no '..', no absolute path)")


def canonical_json(scene: Scene) -> str:
    """Return the scene as compact JSON with sorted keys (what the content hash covers)."""
    return json.dumps(scene.model_dump(mode="json", by_alias=True), sort_keys=True, separators=(",", ":"))


# --------------------------------------------------------------------------- errors


class SceneError(ValueError):
    """A scene failed validation; `problems` lists one 'path: message' string per error."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        super().__init__("; ".join(problems))


def json_path(loc: tuple[Any, ...]) -> str:
    """Return a JSON path like ``objects[2].radius`` for a pydantic error location."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


_UNION_TAGS = {"sphere", "plane", "box", "mesh", "volume", "point", "directional", "area", "image", "checker",
               "noise", "turbulence", "wood", "marble", "constant"}


def _strip_union_tags(loc: tuple[Any, ...]) -> tuple[Any, ...]:
    # pydantic inserts the chosen branch of a discriminated union into the location
    # (objects.0.sphere.radius); a JSON path has no such step.
    out = []
    for i, part in enumerate(loc):
        if isinstance(part, str) and i > 0:
            prev = loc[i - 1]
            in_union = isinstance(prev, int) or prev in ("shape", "density") or (i >= 2 and loc[i - 2] == "textures")
            branch = part in ("float", "int", "str") or part.startswith(("function-", "tagged-union[", "constrained-"))
            if (in_union and part in _UNION_TAGS) or branch or "[" in part:
                continue
        out.append(part)
    return tuple(out)


_WRONG_TYPE = {"float_type": "must be a number", "int_type": "must be an integer", "bool_type": "must be true or false"}


def _what(value: Any) -> str:
    # ", not the string '40'" for a value of the wrong JSON type (empty when there is nothing to say)
    if isinstance(value, str):
        return f", not the string {value[:40]!r}"
    if isinstance(value, bool):
        return f", not {str(value).lower()}"
    if isinstance(value, float):
        return f", not {value!r}"
    if value is None:
        return ", not null"
    return ""


def _schema_node(schema: dict[str, Any], node: Any) -> Any:
    # follow $ref and the Optional[...] wrapper (anyOf with null) to the object a key would belong to
    defs = schema.get("$defs", {})
    for _ in range(16):
        if not isinstance(node, dict):
            return node
        ref = node.get("$ref", "")
        if ref.startswith("#/$defs/"):
            node = defs.get(ref[8:])
            continue
        branches = [b for b in node.get("anyOf", ()) if b != {"type": "null"}]
        if "properties" not in node and len(branches) == 1:
            node = branches[0]
            continue
        return node
    return node


def known_keys(schema: dict[str, Any], loc: tuple[Any, ...]) -> list[str]:
    """Return the keys the object at pydantic error location `loc` may have, from a JSON Schema (empty if unknown).

    `loc` is the raw location (before :func:`_strip_union_tags`): pydantic names the branch of a discriminated
    union it chose (objects.0.sphere.radius), which picks the branch's schema here."""
    node = _schema_node(schema, schema)
    for step in loc:
        node = _schema_node(schema, node)
        if not isinstance(node, dict):
            return []
        mapping = (node.get("discriminator") or {}).get("mapping") or {}
        if isinstance(step, str) and step in mapping:
            node = {"$ref": mapping[step]}
        elif isinstance(step, int) and "items" in node:
            node = node["items"]
        elif isinstance(step, str) and step in node.get("properties", {}):
            node = node["properties"][step]
        elif isinstance(step, str) and isinstance(node.get("additionalProperties"), dict):
            node = node["additionalProperties"]
        elif isinstance(step, str) and (step.startswith(("function-", "tagged-union[", "constrained-"))
                                        or step in ("float", "int", "str")):
            continue  # pydantic's name for a validator or union branch, not a key
        else:
            return []
    node = _schema_node(schema, node)
    return list(node.get("properties", {})) if isinstance(node, dict) else []


def did_you_mean(key: Any, candidates: list[str]) -> str:
    """Return " (did you mean 'x'?)" for the candidate closest to an unknown `key`, or "" if none is close."""
    import difflib

    close = difflib.get_close_matches(str(key), candidates, n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


@functools.lru_cache(maxsize=1)
def _schema_for_hints() -> dict[str, Any]:
    return Scene.model_json_schema(by_alias=True)


def format_problems(err: ValidationError) -> list[str]:
    """Return 'json.path: message' strings for a pydantic ValidationError."""
    problems = []
    errors = err.errors(include_url=False)
    # In a union (colour | number | texture name), the branch that got furthest says what is wrong:
    # drop "should be a valid number/string" from the other branches when a deeper error exists.
    deep = {_strip_union_tags(tuple(e["loc"]))[:-1] for e in errors if len(e["loc"]) > 1}
    shallow = {"float_type", "float_parsing", "string_type", "string_pattern_mismatch", "tuple_type"}
    errors = [e for e in errors if not (e["type"] in shallow and _strip_union_tags(tuple(e["loc"])) in deep)]
    # A number where a triple or a number belongs: say what is wrong with the number, not "not a tuple".
    typed = {_strip_union_tags(tuple(e["loc"])) for e in errors if e["type"] in _WRONG_TYPE}
    errors = [e for e in errors if not (e["type"] == "tuple_type" and _strip_union_tags(tuple(e["loc"])) in typed)]
    for e in errors:
        # Drop discriminator tags and union-branch names pydantic inserts into the location.
        loc = _strip_union_tags(tuple(e["loc"]))
        msg = e["msg"].removeprefix("Value error, ")
        ctx = e.get("ctx") or {}
        if e["type"] == "extra_forbidden":
            raw = tuple(e["loc"])
            msg = "unknown key (not part of the scene format)" + did_you_mean(
                raw[-1], known_keys(_schema_for_hints(), raw[:-1]))
        elif e["type"] in ("finite_number",):
            msg = "must be a finite number (no NaN or infinity)"
        elif "le" in ctx and e["type"] == "less_than_equal":
            msg = f"must be at most {ctx['le']} (the limit)"
        elif e["type"] in _WRONG_TYPE:
            msg = _WRONG_TYPE[e["type"]] + _what(e.get("input"))
        path = json_path(loc)
        if e["type"] == "value_error" and not loc and ": " in msg:
            # root-level reference errors carry their own paths, one per '; '
            problems.extend(msg.split("; "))
            continue
        problems.append(f"{path}: {msg}" if path else msg)
    return problems


def parse_scene(data: Any) -> Scene:
    """Return a validated Scene from a dict or JSON text; raise SceneError naming each bad path."""
    try:
        if isinstance(data, (str, bytes, bytearray)):
            return Scene.model_validate_json(data)
        return Scene.model_validate(data)
    except ValidationError as err:
        raise SceneError(format_problems(err)) from None


def scene_schema() -> dict[str, Any]:
    """Return the JSON Schema of the scene format."""
    return Scene.model_json_schema(by_alias=True)
