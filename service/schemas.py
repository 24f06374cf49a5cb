"""Request and response models of the HTTP API (the scene itself is renderer.scene.Scene)."""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, StrictBool, StrictInt, computed_field, field_validator

from renderer.scene import LIMITS

NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9 _.,=+\-]{0,127}$")


def check_name(v: str | None) -> str | None:
    if v is None:
        return v
    if ".." in v or "/" in v or "\\" in v or not NAME_RE.match(v):
        raise ValueError("names are 1-128 characters of letters, digits, space and _ . , = + - "
                         "(no '/', '\\' or '..')")
    return v


# seconds a job may refine for: positive, at most a week
TimeLimit = Annotated[float, Strict(), Field(gt=0, le=7 * 86400, allow_inf_nan=False)]


class JobCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    scene: dict[str, Any] = Field(description="a scene (see GET /v1/schema/scene)")
    name: str | None = Field(default=None, description="a label; no path characters")
    priority: StrictInt = Field(default=0, ge=-1000, le=1000, description="higher runs first; FIFO within a priority")
    tile_size: StrictInt | None = Field(default=None, ge=8, le=1024, description="tile side in pixels (default: "
                                        "the server's, a larger one for progressive sampling, which is rendered by "
                                        "passes over the whole frame)")
    aovs: StrictBool = Field(default=False, description="also render each pixel's first-hit AOVs (albedo, normal N, "
                             "depth Z, object id): GET image.exr?aovs=1 has them as extra channels")
    denoise: StrictBool | None = Field(default=None, description="denoise the finished image once with Open Image "
                                       "Denoise, guided by albedo and normals (implies aovs): image.png/.exr/.ppm "
                                       "serve the denoised image, ?raw=1 the raw render. Default: the scene's "
                                       "image.denoise; given, true or false, it overrides the scene's")
    time_limit: TimeLimit | None = Field(default=None, description="progressive sampling: seconds after which the job "
                                         "starts no more refinement and ends once every tile has its first pass and "
                                         "the passes in flight are done: a full image (what it reached is in "
                                         "progress.error)")

    @field_validator("name")
    @classmethod
    def _name(cls, v):
        return check_name(v)


class JobContinue(BaseModel):
    """Refine a done progressive job further from its stored state: a tighter target, more samples, more time."""

    model_config = ConfigDict(extra="forbid")

    target_error: Annotated[float, Strict(), Field(gt=0, le=1, allow_inf_nan=False)] | None = Field(
        default=None, description="the new sampling.target_error: at most the job's (continuing refines)")
    max_spp: Annotated[int, Strict(), Field(ge=1, le=LIMITS["max_spp"])] | None = Field(
        default=None, description="the new sampling.max_spp: at least the job's")
    time_limit: TimeLimit | None = Field(default=None, description="seconds from now after which the job starts no "
                                         "more refinement (as a new job's time_limit; default: none)")


class ErrorProgress(BaseModel):
    mean: float = Field(description="mean of the per-pixel estimate of the displayed error")
    p95: float = Field(description="95th percentile of it")
    at_target: float = Field(description="fraction of pixels whose estimate is at or below sampling.target_error")


class Progress(BaseModel):
    tiles_done: int
    tiles_total: int
    fraction: float
    rays: int
    samples: int
    elapsed: float | None = Field(description="seconds since the first tile was leased")
    eta: float | None = Field(description="estimated seconds until the job is done, from the measured cost of its "
                              "finished work (tile jobs: seconds per pixel over the stratified tile order; "
                              "progressive jobs: the samples each pixel still takes to reach target_error at the "
                              "measured error decay, capped by max_spp and time_limit); 0 when done, null while "
                              "nothing is measured yet or the job will not finish")
    eta_range: list[float] | None = Field(default=None, min_length=2, max_length=2, description="[low, high] "
                                          "seconds: where the remaining time lies with about 95% confidence if "
                                          "the work left costs what the finished work measured (from the spread "
                                          "of its batches' costs and of the tiles' error decay); null when eta is")
    passes: int | None = Field(default=None, description="progressive jobs: the passes begun over the frame (pass 0 "
                               "covers every tile cheaply, each later one refines the pixels above target)")
    error: ErrorProgress | None = Field(default=None, description="progressive jobs: the per-pixel error estimate "
                                        "over the tiles rendered so far")


class JobPublic(BaseModel):
    """A job as the API shows it, read from a queue JobRecord (``model_validate(record, from_attributes=True)``)."""

    model_config = ConfigDict(from_attributes=True)

    id: str
    name: str | None
    status: Literal["queued", "running", "done", "failed", "cancelled"]
    priority: int
    created_at: float
    started_at: float | None
    finished_at: float | None
    width: int
    height: int
    tile_size: int
    batch_id: str | None
    error: str | None
    progress: Progress
    revision: int = Field(default=0, description="how often the job was continued (POST /v1/jobs/{id}/continue)")
    meta: dict[str, Any] = {}
    notice: str | None = Field(default=None, description="why a live job is not progressing (e.g. the disk is full)")

    @computed_field(description="the job renders first-hit AOVs (image.exr?aovs=1)")
    @property
    def aovs(self) -> bool:
        return bool(self.meta.get("aovs") or self.meta.get("denoise"))

    @computed_field(description="the finished image is denoised (image.*?raw=1: the raw render)")
    @property
    def denoise(self) -> bool:
        return bool(self.meta.get("denoise"))

    @computed_field
    @property
    def links(self) -> dict[str, str]:
        base = f"/v1/jobs/{self.id}"
        extra = {}
        if self.aovs:
            extra["image_exr_aovs"] = f"{base}/image.exr?aovs=1"
        if self.denoise:
            extra.update({"raw_png": f"{base}/image.png?raw=1", "raw_exr": f"{base}/image.exr?raw=1",
                          "raw_ppm": f"{base}/image.ppm?raw=1"})
        if self.meta.get("passes"):
            extra["continue"] = f"{base}/continue"
        return {
            "self": base,
            "cancel": f"{base}/cancel",
            "events": f"{base}/events",
            "stream": f"{base}/stream",
            "image_png": f"{base}/image.png",
            "image_exr": f"{base}/image.exr",
            "image_ppm": f"{base}/image.ppm",
            "heatmap_png": f"{base}/heatmap.png",
            "heatmap_exr": f"{base}/heatmap.exr",
            "viewer": f"/jobs/{self.id}",
            **extra,
        }


class JobList(BaseModel):
    items: list[JobPublic]
    total: int
    limit: int
    offset: int


class BatchCreate(BaseModel):
    """Either `jobs` (a list of job bodies) or `scene` plus an optional `sweep` over dotted paths."""

    model_config = ConfigDict(extra="forbid")

    jobs: list[JobCreate] | None = None
    scene: dict[str, Any] | None = None
    sweep: dict[str, list[Any]] | None = Field(
        default=None, description="dotted path -> values, e.g. {'camera.fov': [30, 40]}; expands to the cross product")
    name: str | None = None
    priority: StrictInt = Field(default=0, ge=-1000, le=1000)
    tile_size: StrictInt | None = Field(default=None, ge=8, le=1024)
    aovs: StrictBool = Field(default=False, description="with `scene` + `sweep`: every job renders first-hit AOVs "
                             "(as a job's `aovs`)")
    denoise: StrictBool | None = Field(default=None, description="with `scene` + `sweep`: every job's `denoise` "
                                       "(default: the scene's image.denoise)")
    time_limit: TimeLimit | None = Field(default=None, description="with `scene` + `sweep`: every job's time_limit "
                                         "(progressive sampling)")

    @field_validator("name")
    @classmethod
    def _name(cls, v):
        return check_name(v)

    @field_validator("sweep")
    @classmethod
    def _sweep(cls, v):
        if v is None:
            return v
        for key, values in v.items():
            if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+|\[\d+\])*", key):
                raise ValueError(f"'{key}' is not a dotted path like camera.fov or objects[0].radius")
            if not values:
                raise ValueError(f"'{key}' needs at least one value")
        return v


class BatchPublic(BaseModel):
    id: str
    status: str
    created_at: float
    counts: dict[str, int]
    progress: Progress
    meta: dict[str, Any] = {}
    jobs: list[JobPublic]


class AssetPublic(BaseModel):
    id: str
    size: int
    kind: str


def _inline_defs(node, defs):
    # replace {"$ref": "#/$defs/X"} by X itself (an inline OpenAPI request body has no $defs of its own)
    if isinstance(node, dict):
        ref = node.get("$ref", "")
        if ref.startswith("#/$defs/"):
            return _inline_defs(defs[ref[8:]], defs)
        return {k: _inline_defs(v, defs) for k, v in node.items()}
    if isinstance(node, list):
        return [_inline_defs(v, defs) for v in node]
    return node


def json_body(model: type[BaseModel]) -> dict[str, Any]:
    """Return `openapi_extra` declaring a JSON request body of `model` (for routes that read the body
    themselves, to report every problem by its JSON path)."""
    schema = model.model_json_schema()
    defs = schema.pop("$defs", {})
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": _inline_defs(schema, defs)}}}}


def links_to_job(id_pointer: str = "$response.body#/id") -> dict[str, Any]:
    """Return OpenAPI response links from a created job to the operations that take its id."""
    ops = {"GetJob": "get_job_v1_jobs__job_id__get", "JobTiles": "job_tiles_v1_jobs__job_id__tiles_get",
           "CancelJob": "cancel_job_v1_jobs__job_id__cancel_post", "DeleteJob": "delete_job_v1_jobs__job_id__delete",
           "JobImage": "image_v1_jobs__job_id__image__fmt__get", "JobHeatmap": "heatmap_v1_jobs__job_id__heatmap__fmt__get"}
    return {name: {"operationId": op, "parameters": {"job_id": id_pointer}} for name, op in ops.items()}
