"""Compiling a validated Scene into flat arrays, an accelerator and the set of features it uses.

The compiled scene is what the integrator reads: struct-of-array tables for
primitives, materials and lights, compiled textures and volumes, and
`features`, the stages this scene needs (stages not listed are never entered).
Compiling is done once per process per scene content hash (`get_compiled`).
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from . import meshes
from .accel import Accelerator
from .assets import AssetError, AssetResolver
from .camera import Camera
from .features import Features
from .sampling import grid_shape
from .scene import LIMITS, Box, Mesh, Plane, Scene, Sphere, Volume
from .stats import max_samples_per_pixel

MAPPING_CODES = {None: -1, "uv": 0, "spherical": 1, "planar": 2, "cylindrical": 3}
COLOR_FIELDS = ("diffuse", "specular", "emissive", "reflect", "transmit")


@dataclass
class MaterialTable:
    """Materials as arrays over m materials; a textured field has its constant zeroed and tex[:, k] >= 0.

    diffuse, specular, emissive, reflect, transmit : (m,3) float64; tex : (m,5) int64 texture index per
    COLOR_FIELDS entry (-1 = constant); shininess, ior : (m,); glossy_exp, translucent_exp : (m,) (-1 = none);
    glossy_samples, translucent_samples : (m,) int64; bump_tex : (m,) int64 (-1 = none); bump_scale : (m,)
    """

    names: list[str]
    diffuse: np.ndarray
    specular: np.ndarray
    emissive: np.ndarray
    reflect: np.ndarray
    transmit: np.ndarray
    tex: np.ndarray
    shininess: np.ndarray
    ior: np.ndarray
    glossy_exp: np.ndarray
    glossy_samples: np.ndarray
    translucent_exp: np.ndarray
    translucent_samples: np.ndarray
    bump_tex: np.ndarray
    bump_scale: np.ndarray


class GeometryTable(NamedTuple):
    """Per-primitive arrays the per-hit kernels read (numba takes the tuple as one argument).

    sph_c : (ns, 3), sph_r : (ns,); pl_p, pl_n : (np, 3); box_min, box_max : (nb, 3); vertices : (nv, 3) float64;
    triangles : (nt, 3) int64; tri_err : (nt,) float64; vertex_normals : (nv, 3) float64 (zeros where unused);
    tri_smooth : (nt,) bool; *_mat, *_obj : int64 material / object index per primitive of each kind.
    """

    sph_c: np.ndarray
    sph_r: np.ndarray
    pl_p: np.ndarray
    pl_n: np.ndarray
    box_min: np.ndarray
    box_max: np.ndarray
    vertices: np.ndarray
    triangles: np.ndarray
    tri_err: np.ndarray
    vertex_normals: np.ndarray
    tri_smooth: np.ndarray
    sphere_mat: np.ndarray
    sphere_obj: np.ndarray
    plane_mat: np.ndarray
    plane_obj: np.ndarray
    box_mat: np.ndarray
    box_obj: np.ndarray
    tri_mat: np.ndarray
    tri_obj: np.ndarray


class MaterialKernelTable(NamedTuple):
    """Material arrays over m materials, as the kernels read them (see compile.MaterialTable).

    diffuse, specular, emissive, reflect, transmit : (m, 3) float64; shininess, ior, glossy_exp,
    translucent_exp : (m,) float64; glossy_samples, translucent_samples : (m,) int64; glossy_gx,
    translucent_gx : (m,) int64 columns of the lobe rays' stratification grid (rows = samples / gx).
    """

    diffuse: np.ndarray
    specular: np.ndarray
    emissive: np.ndarray
    reflect: np.ndarray
    transmit: np.ndarray
    shininess: np.ndarray
    ior: np.ndarray
    glossy_exp: np.ndarray
    translucent_exp: np.ndarray
    glossy_samples: np.ndarray
    translucent_samples: np.ndarray
    glossy_gx: np.ndarray
    translucent_gx: np.ndarray


class LightKernelTable(NamedTuple):
    """The lights as the lighting kernel reads them (see LightTable); area_gx, area_gy : (na,) int64 columns and
    rows of each area light's stratification grid (gx * gy == samples)."""

    point_pos: np.ndarray
    point_color: np.ndarray
    point_inv_sq: np.ndarray
    dir_dir: np.ndarray
    dir_color: np.ndarray
    area_center: np.ndarray
    area_radius: np.ndarray
    area_color: np.ndarray
    area_samples: np.ndarray
    area_gx: np.ndarray
    area_gy: np.ndarray
    area_inv_sq: np.ndarray


@dataclass
class LightTable:
    """Point lights (pos, color, inverse_square), directional (dir = direction light travels), spherical area lights."""

    point_pos: np.ndarray
    point_color: np.ndarray
    point_inv_sq: np.ndarray
    dir_dir: np.ndarray
    dir_color: np.ndarray
    area_center: np.ndarray
    area_radius: np.ndarray
    area_color: np.ndarray
    area_samples: np.ndarray
    area_inv_sq: np.ndarray

    @property
    def count(self) -> int:
        return len(self.point_pos) + len(self.dir_dir) + len(self.area_center)


@dataclass
class CompiledScene:
    """Everything the integrator needs, as arrays.  Picklable (the Embree scene is rebuilt lazily)."""

    scene: Scene
    hash: str
    width: int
    height: int
    camera: Camera
    accel: Accelerator
    materials: MaterialTable
    lights: LightTable
    # per-primitive attributes
    sphere_mat: np.ndarray
    sphere_obj: np.ndarray
    plane_mat: np.ndarray
    plane_obj: np.ndarray
    plane_u: np.ndarray
    plane_v: np.ndarray
    box_mat: np.ndarray
    box_obj: np.ndarray
    tri_mat: np.ndarray
    tri_obj: np.ndarray
    vertex_normals: np.ndarray | None
    vertex_uvs: np.ndarray | None
    tri_has_uv: np.ndarray
    tri_smooth: np.ndarray
    # per-object: mapping code, world->object matrix (for solid textures)
    obj_mapping: np.ndarray
    obj_world_to_object: np.ndarray
    textures: list[Any] = field(default_factory=list)
    texture_names: list[str] = field(default_factory=list)
    volumes: list[Any] = field(default_factory=list)
    features: Features = Features()
    max_samples_per_pixel: int = 4
    scene_scale: float = 1.0
    # the per-hit kernels' views of the tables above (renderer/interaction.py)
    geometry_table: Any = None
    material_kernel_table: Any = None
    light_kernel_table: Any = None
    # bytes of the geometry's arrays (the accelerator's and the per-primitive tables; textures are not counted:
    # their pyramids live in renderer.compilecache)
    array_bytes: int = 0
    # per object: (n_objects,) bool, True where a hit on its inside can see no light (dark_inside)
    dark_inside: np.ndarray | None = None


def _color_or_texture(value: Any, tex_index: dict[str, int]) -> tuple[tuple[float, float, float], int]:
    if isinstance(value, str):
        return (0.0, 0.0, 0.0), tex_index[value]
    return tuple(value), -1


def _materials(scene: Scene, tex_index: dict[str, int]) -> tuple[MaterialTable, dict[str, int]]:
    names = sorted(scene.materials)
    index = {n: i for i, n in enumerate(names)}
    m = max(len(names), 1)
    cols = {f: np.zeros((m, 3)) for f in COLOR_FIELDS}
    tex = np.full((m, len(COLOR_FIELDS)), -1, np.int64)
    shin = np.zeros(m)
    ior = np.ones(m)
    gexp = np.full(m, -1.0)
    gs = np.ones(m, np.int64)
    texp = np.full(m, -1.0)
    ts = np.ones(m, np.int64)
    btex = np.full(m, -1, np.int64)
    bscale = np.zeros(m)
    for i, name in enumerate(names):
        mat = scene.materials[name]
        for k, f in enumerate(COLOR_FIELDS):
            cols[f][i], tex[i, k] = _color_or_texture(getattr(mat, f), tex_index)
        shin[i] = mat.shininess
        ior[i] = mat.ior
        if mat.glossy is not None:
            gexp[i], gs[i] = mat.glossy.exponent, mat.glossy.samples
        if mat.translucent is not None:
            texp[i], ts[i] = mat.translucent.exponent, mat.translucent.samples
        if mat.bump is not None:
            btex[i], bscale[i] = tex_index[mat.bump.texture], mat.bump.scale
    table = MaterialTable(names, cols["diffuse"], cols["specular"], cols["emissive"], cols["reflect"],
                          cols["transmit"], tex, shin, ior, gexp, gs, texp, ts, btex, bscale)
    return table, index


def _lights(scene: Scene) -> LightTable:
    pts = [l for l in scene.lights if l.type == "point"]
    dirs = [l for l in scene.lights if l.type == "directional"]
    areas = [l for l in scene.lights if l.type == "area"]
    ddir = np.array([l.direction for l in dirs], np.float64).reshape(-1, 3)
    if len(ddir):
        ddir /= np.linalg.norm(ddir, axis=1, keepdims=True)
    return LightTable(
        point_pos=np.array([l.position for l in pts], np.float64).reshape(-1, 3),
        point_color=np.array([l.color for l in pts], np.float64).reshape(-1, 3),
        point_inv_sq=np.array([l.falloff == "inverse_square" for l in pts], bool),
        dir_dir=ddir,
        dir_color=np.array([l.color for l in dirs], np.float64).reshape(-1, 3),
        area_center=np.array([l.shape.center for l in areas], np.float64).reshape(-1, 3),
        area_radius=np.array([l.shape.radius for l in areas], np.float64),
        area_color=np.array([l.color for l in areas], np.float64).reshape(-1, 3),
        area_samples=np.array([l.samples for l in areas], np.int64),
        area_inv_sq=np.array([l.falloff == "inverse_square" for l in areas], bool),
    )


def dark_inside(scene: Scene) -> np.ndarray:
    """Return (n_objects,) bool: True for each sphere and box whose inside no light of the scene is in.

    Shadow rays stop at every surface, so a light sample seen from a hit on the inside of a closed surface
    (the ray came from within it: ``front`` is False) is occluded by that surface unless the light is inside
    too: such hits need no light samples.  A light counts as inside unless it is clear of the object by a
    margin (a point light on the surface, an area light touching it, count as inside); directional lights are
    never inside.  Planes, meshes (not known to be closed) and volumes are never dark.
    """
    dark = np.zeros(len(scene.objects), bool)
    lights = [(np.array(l.position, float), 0.0) if l.type == "point" else (np.array(l.shape.center, float),
              float(l.shape.radius)) for l in scene.lights if l.type != "directional"]
    for i, obj in enumerate(scene.objects):
        if isinstance(obj, Sphere):
            c, r = np.array(obj.center, float), float(obj.radius)
            clear = [np.linalg.norm(p - c) - r - lr for p, lr in lights]
            size = r
        elif isinstance(obj, Box):
            lo, hi = np.array(obj.min, float), np.array(obj.max, float)
            clear = [np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0)) - lr for p, lr in lights]
            size = float(np.abs(np.concatenate([lo, hi])).max())
        else:
            continue
        margin = 1e-6 * max(size, max((float(np.abs(p).max()) + lr for p, lr in lights), default=0.0), 1.0)
        dark[i] = all(d > margin for d in clear)
    return dark


def _plane_axes(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # u, v axes for planar mapping: u = normalise(helper x n), v = n x u (world y projects to +v on floors)
    helper = np.where(np.abs(n[:, 1:2]) < 0.9, np.array([[0.0, 1.0, 0.0]]), np.array([[0.0, 0.0, -1.0]]))
    u = np.cross(helper, n)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(n, u)
    return u, v


def _load_mesh(obj: Mesh, path: str, resolver: AssetResolver) -> meshes.TriangleData:
    if obj.vertices is not None:
        data = meshes.TriangleData(
            np.array(obj.vertices, np.float64).reshape(-1, 3),
            np.array(obj.triangles, np.int64).reshape(-1, 3),
            None if obj.normals is None else np.array(obj.normals, np.float64).reshape(-1, 3),
            None if obj.uvs is None else np.array(obj.uvs, np.float64).reshape(-1, 2),
        )
    else:
        file = resolver.resolve(obj, path, ".obj")
        try:
            text = Path(file).read_text(encoding="utf-8", errors="replace")
            data = meshes.parse_obj(text, LIMITS["max_triangles"])
        except meshes.MeshError as exc:
            raise AssetError(f"{path}: {exc}") from None
    return data


def _joined(parts: list[np.ndarray], empty: tuple[int, ...], dtype) -> np.ndarray:
    # the meshes' arrays end to end (one mesh's own array, not a copy of it)
    if not parts:
        return np.zeros(empty, dtype)
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


class _MeshPart(NamedTuple):
    # one mesh object's share of the compiled tables (see _compile_mesh)
    arrays: tuple  # vertices, triangles (indices into the scene's vertices), tri_mat, tri_obj, normals, uvs, has_uv, smooth
    world_to_object: np.ndarray
    vertices: int
    triangles_read: int  # as the file or the scene gives them (the limit counts these)
    has_uvs: bool


def _compile_mesh(obj: Mesh, i: int, path: str, resolver: AssetResolver, material: int, n_verts: int,
                  n_tris: int) -> _MeshPart:
    # mesh object i (JSON path `path`) in world space, its triangles after the n_tris of the meshes before it
    # (their n_verts vertices first), without the triangles no ray can see (meshes.visible_triangles)
    data = _load_mesh(obj, path, resolver)
    o2w = meshes.transform_matrix(obj.transform)
    v = meshes.apply_points(o2w, data.vertices)
    nv, read = len(v), len(data.triangles)
    if n_tris + read > LIMITS["max_triangles"]:
        raise AssetError(f"{path}: the scene's meshes exceed the limit of {LIMITS['max_triangles']} triangles")
    keep = meshes.visible_triangles(v, data.triangles)  # no zero-area or repeated triangles
    tri = data.triangles if keep is None else data.triangles[keep]
    del keep
    nt = len(tri)
    if obj.smooth:
        nrm = meshes.apply_normals(o2w, data.normals) if data.normals is not None else meshes.vertex_normals(v, tri)
    else:
        nrm = np.zeros((nv, 3))
    arrays = (v, tri + n_verts if n_verts else tri, np.full(nt, material, np.int64), np.full(nt, i, np.int64), nrm,
              data.uvs if data.uvs is not None else np.zeros((nv, 2)), np.full(nt, data.uvs is not None),
              np.full(nt, bool(obj.smooth)))
    return _MeshPart(arrays, np.linalg.inv(o2w), nv, read, data.uvs is not None)


def _features(accel: Accelerator, materials: MaterialTable, lights: LightTable, scene: Scene, used_mats: set,
              has_volumes: bool, smooth: bool) -> set[str]:
    # the stages a scene needs: those its primitives, the materials they use, its lights and camera call for
    features: set[str] = set()
    used = np.array(sorted(used_mats), np.int64)
    if len(accel.triangles):
        features.add("triangles")
    if accel.has_analytic:
        features.add("analytic")
    if len(used):
        if (materials.reflect[used].max() > 0) or (materials.tex[used, 3] >= 0).any():
            features.add("reflection")
        if (materials.transmit[used].max() > 0) or (materials.tex[used, 4] >= 0).any():
            features.add("refraction")
        if (materials.glossy_exp[used] >= 0).any():
            features.add("glossy")
        if (materials.translucent_exp[used] >= 0).any():
            features.add("translucent")
        if (materials.tex[used] >= 0).any():
            features.add("textures")
        if (materials.bump_tex[used] >= 0).any():
            features.add("bump")
        if (materials.specular[used].max() > 0) or (materials.tex[used, 1] >= 0).any():
            features.add("specular")
    if has_volumes:
        features.add("volumes")
    if lights.count:
        features.add("lights")
    if len(lights.area_center):
        features.add("area_lights")
    if scene.camera.aperture > 0:
        features.add("depth_of_field")
    if len(accel.triangles) and smooth:
        features.add("smooth_normals")
    return features


def _textures(scene: Scene, names: list[str], resolver: AssetResolver) -> list[Any]:
    # the compiled textures, in the order of `names`
    if not names:
        return []
    from .textures import ImageDecodes, compile_texture

    decodes = ImageDecodes()  # this compile only: each image file decoded once, texels budgeted
    return [compile_texture(scene.textures[n], resolver, f"textures.{n}", decodes) for n in names]


def compile_scene(scene: Scene, resolver: AssetResolver | None = None) -> CompiledScene:
    """Return the compiled form of a validated scene; raise AssetError naming the JSON path of bad data."""
    resolver = resolver or AssetResolver()
    tex_names = sorted(scene.textures)
    tex_index = {n: i for i, n in enumerate(tex_names)}
    textures = _textures(scene, tex_names, resolver)
    materials, mat_index = _materials(scene, tex_index)

    sph_c, sph_r, sph_mat, sph_obj = [], [], [], []
    pl_p, pl_n, pl_mat, pl_obj = [], [], [], []
    bx_min, bx_max, bx_mat, bx_obj = [], [], [], []
    verts, tris, tmat, tobj, vnorm, vuv, thas_uv, tsmooth = [], [], [], [], [], [], [], []
    obj_mapping, obj_w2o = [], []
    volumes: list[Any] = []
    n_verts = 0
    n_tris = 0
    for i, obj in enumerate(scene.objects):
        path = f"objects[{i}]"
        w2o = np.eye(4)
        mapping = getattr(obj, "mapping", None)
        if isinstance(obj, Sphere):
            sph_c.append(obj.center)
            sph_r.append(obj.radius)
            sph_mat.append(mat_index[obj.material])
            sph_obj.append(i)
            w2o[:3, 3] = -np.array(obj.center)
            mapping = mapping or "spherical"
        elif isinstance(obj, Plane):
            pl_p.append(obj.point)
            pl_n.append(np.array(obj.normal) / np.linalg.norm(obj.normal))
            pl_mat.append(mat_index[obj.material])
            pl_obj.append(i)
            w2o[:3, 3] = -np.array(obj.point)
            mapping = mapping or "planar"
        elif isinstance(obj, Box):
            bx_min.append(obj.min)
            bx_max.append(obj.max)
            bx_mat.append(mat_index[obj.material])
            bx_obj.append(i)
            w2o[:3, 3] = -(np.array(obj.min) + np.array(obj.max)) / 2
            mapping = mapping or "planar"
        elif isinstance(obj, Mesh):
            m = _compile_mesh(obj, i, path, resolver, mat_index[obj.material], n_verts, n_tris)
            for parts, part in zip((verts, tris, tmat, tobj, vnorm, vuv, thas_uv, tsmooth), m.arrays):
                parts.append(part)
            w2o = m.world_to_object
            n_verts += m.vertices
            n_tris += m.triangles_read
            mapping = mapping or ("uv" if m.has_uvs else "planar")
        elif isinstance(obj, Volume):
            from .volumes import compile_volume

            volumes.append(compile_volume(obj, i, scene, textures, tex_index))
            mapping = None
        obj_mapping.append(MAPPING_CODES[mapping])
        obj_w2o.append(w2o)

    pl_n_arr = np.array(pl_n, np.float64).reshape(-1, 3)
    plane_u, plane_v = _plane_axes(pl_n_arr) if len(pl_n_arr) else (np.zeros((0, 3)), np.zeros((0, 3)))
    vertices = _joined(verts, (0, 3), np.float64)
    triangles = _joined(tris, (0, 3), np.int64)
    del verts, tris
    accel = Accelerator(np.array(sph_c).reshape(-1, 3), np.array(sph_r, np.float64), np.array(pl_p).reshape(-1, 3),
                        pl_n_arr, np.array(bx_min).reshape(-1, 3), np.array(bx_max).reshape(-1, 3), vertices, triangles)
    lights = _lights(scene)

    # one material per mesh; the stages this scene needs
    used_mats = set(sph_mat) | set(pl_mat) | set(bx_mat) | {int(t[0]) for t in tmat if len(t)}
    features = _features(accel, materials, lights, scene, used_mats, bool(volumes), any(t.any() for t in tsmooth))

    finite = [np.abs(np.array(a)).max() for a in (sph_c, pl_p, bx_min, bx_max) if len(a)]
    finite += [float(np.max(sph_r))] if sph_r else []
    finite += [np.abs(vertices).max()] if len(vertices) else []
    scale = max(finite) if finite else 1.0

    cs = CompiledScene(
        scene=scene,
        hash=scene.content_hash(),
        width=scene.image.width,
        height=scene.image.height,
        camera=Camera(scene.camera, scene.image.width, scene.image.height),
        accel=accel,
        materials=materials,
        lights=lights,
        sphere_mat=np.array(sph_mat, np.int64),
        sphere_obj=np.array(sph_obj, np.int64),
        plane_mat=np.array(pl_mat, np.int64),
        plane_obj=np.array(pl_obj, np.int64),
        plane_u=plane_u,
        plane_v=plane_v,
        box_mat=np.array(bx_mat, np.int64),
        box_obj=np.array(bx_obj, np.int64),
        tri_mat=_joined(tmat, (0,), np.int64),
        tri_obj=_joined(tobj, (0,), np.int64),
        vertex_normals=_joined(vnorm, (0, 3), np.float64) if vnorm else None,
        vertex_uvs=_joined(vuv, (0, 2), np.float64) if vuv else None,
        tri_has_uv=_joined(thas_uv, (0,), bool),
        tri_smooth=_joined(tsmooth, (0,), bool),
        obj_mapping=np.array(obj_mapping, np.int64),
        obj_world_to_object=np.array(obj_w2o, np.float64).reshape(-1, 4, 4),
        textures=textures,
        texture_names=tex_names,
        volumes=volumes,
        features=Features.of(features),
        max_samples_per_pixel=max_samples_per_pixel(scene.sampling),
        scene_scale=float(scale),
        dark_inside=dark_inside(scene),
    )
    cs.geometry_table = _geometry_table(cs)
    cs.material_kernel_table = _material_kernel_table(materials)
    grids = [grid_shape(int(n)) for n in lights.area_samples]
    c = np.ascontiguousarray
    cs.light_kernel_table = LightKernelTable(
        c(lights.point_pos), c(lights.point_color), c(lights.point_inv_sq), c(lights.dir_dir), c(lights.dir_color),
        c(lights.area_center), c(lights.area_radius, np.float64), c(lights.area_color), c(lights.area_samples),
        np.array([g[0] for g in grids], np.int64).reshape(-1), np.array([g[1] for g in grids], np.int64).reshape(-1),
        c(lights.area_inv_sq))
    cs.array_bytes = _array_bytes(cs)
    return cs


def _array_bytes(cs: CompiledScene) -> int:
    # the bytes of the distinct arrays of the accelerator, the geometry table and the per-primitive attributes
    seen: dict[int, int] = {}
    for a in [*vars(cs.accel).values(), *cs.geometry_table, *vars(cs).values()]:
        if isinstance(a, np.ndarray):
            seen[a.__array_interface__["data"][0]] = max(seen.get(a.__array_interface__["data"][0], 0), a.nbytes)
    return sum(seen.values())


def _geometry_table(cs: CompiledScene) -> GeometryTable:
    """Return the per-primitive arrays of `cs` as the per-hit kernels read them."""
    ac = cs.accel
    vn = cs.vertex_normals if cs.vertex_normals is not None else np.zeros((0, 3))
    c = np.ascontiguousarray
    return GeometryTable(c(ac.sph_c), c(ac.sph_r), c(ac.pl_p), c(ac.pl_n), c(ac.box_min), c(ac.box_max),
                         c(ac.vertices), c(ac.triangles, np.int64), c(ac.tri_err, np.float64), c(vn, np.float64),
                         c(cs.tri_smooth, np.bool_), c(cs.sphere_mat), c(cs.sphere_obj), c(cs.plane_mat),
                         c(cs.plane_obj), c(cs.box_mat), c(cs.box_obj), c(cs.tri_mat), c(cs.tri_obj))


def _material_kernel_table(mt: MaterialTable) -> MaterialKernelTable:
    """Return the material arrays as the per-hit kernels read them (lobe stratification grids included)."""
    c = np.ascontiguousarray
    return MaterialKernelTable(c(mt.diffuse), c(mt.specular), c(mt.emissive), c(mt.reflect), c(mt.transmit),
                               c(mt.shininess, np.float64), c(mt.ior, np.float64), c(mt.glossy_exp, np.float64),
                               c(mt.translucent_exp, np.float64), c(mt.glossy_samples, np.int64),
                               c(mt.translucent_samples, np.int64),
                               np.array([grid_shape(int(n))[0] for n in mt.glossy_samples], np.int64),
                               np.array([grid_shape(int(n))[0] for n in mt.translucent_samples], np.int64))


_CACHE: "OrderedDict[str, CompiledScene]" = OrderedDict()
_CACHE_SIZE = 4
#: `release_large` keeps the cached compiled scenes whose arrays hold at most this many bytes (by default)
IDLE_KEEP_BYTES = 32 << 20


def release_large(keep_bytes: int | None = None) -> int:
    """Drop the cached compiled scenes whose arrays hold more than `keep_bytes` (with them, their Embree scenes);
    return how many were dropped.  For a process with nothing to render for a while: a mesh of a million
    triangles otherwise stays resident (its tables and BVH) until other scenes push it out of the cache, and a
    small scene's is kept for the next job that renders it."""
    keep = IDLE_KEEP_BYTES if keep_bytes is None else keep_bytes
    large = [k for k, cs in _CACHE.items() if cs.array_bytes > keep]
    for k in large:
        del _CACHE[k]
    return len(large)


def forget_inherited_embree() -> None:
    """In a forked process: drop the Embree scenes the cached compiled scenes inherited (each is rebuilt on use)."""
    for compiled in _CACHE.values():
        compiled.accel.forget_embree()


def cache_key(scene: Scene, resolver: AssetResolver | None = None) -> str:
    """Return the key `get_compiled` caches `scene` under: its content and the folder its assets resolve from."""
    key = scene.content_hash()
    if resolver is not None and resolver.base_dir is not None:
        key = hashlib.sha256(f"{key}:{resolver.base_dir}".encode()).hexdigest()
    return key


def cached(key: str) -> CompiledScene | None:
    """Return the compiled scene cached under `key` (see `cache_key`), marking it most recently used, or None."""
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
    return hit


def _unsampled_key(scene: Scene, resolver: AssetResolver | None) -> str:
    # the content the compiled arrays depend on: the scene's but its sampling and whether its finished image is
    # denoised (image.denoise: the same tiles either way), and its assets' folder
    doc = scene.model_dump(mode="json", by_alias=True)
    doc.pop("sampling", None)
    doc["image"].pop("denoise", None)
    key = hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    return f"{key}:{resolver.base_dir}" if resolver is not None and resolver.base_dir is not None else key


# cache key -> _unsampled_key of the compiled scenes in _CACHE
_UNSAMPLED: dict[str, str] = {}


def get_compiled(scene: Scene, resolver: AssetResolver | None = None) -> CompiledScene:
    """Return the compiled scene, compiling at most once per process per scene content (LRU of 4).

    A scene that differs from a cached one in its sampling alone (a job continued to a tighter target, the same
    scene rendered at another spp) or in ``image.denoise`` shares the cached one's arrays, textures and
    accelerator: nothing compiled depends on the sampling but the per-pixel sample cap, nor on denoising at all."""
    key = cache_key(scene, resolver)
    hit = cached(key)
    if hit is not None:
        return hit
    unsampled = _unsampled_key(scene, resolver)
    twin = next((_CACHE[k] for k, u in reversed(list(_UNSAMPLED.items())) if u == unsampled and k in _CACHE), None)
    if twin is not None:
        compiled = replace(twin, scene=scene, hash=scene.content_hash(),
                           max_samples_per_pixel=max_samples_per_pixel(scene.sampling))
    else:
        compiled = compile_scene(scene, resolver)
    _CACHE[key] = compiled
    _UNSAMPLED[key] = unsampled
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    for k in [k for k in _UNSAMPLED if k not in _CACHE]:
        del _UNSAMPLED[k]
    return compiled
