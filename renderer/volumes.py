"""Volume rendering by ray marching with OVER compositing (SEED item 4, after Levoy).

A volume is a density field f(X) inside a bounding sphere or box.  A ray crossing
it is marched from where it enters to where it leaves (or to the first surface
it hits, or from the camera when it starts inside), in steps of `step` world
units starting at a per-ray jittered offset (no banding).  At each step

    alpha_i = 1 - (1 - clamp(density_scale * f'(X) * absorption))^(step / 0.01)

with f'(X) = max(f(X) - density_offset, 0), times 1 - (r/R)^2 with ``falloff: smooth``,

which is the seed's alpha (density * 0.06) at the seed's step 0.01 and composes
consistently at other step sizes.  Samples are composited front to back with the
OVER operator; since the medium's colour (its `emission`, or its material's
emissive colour like the seed's bounding sphere) is constant, the accumulated
colour is ``emission * A`` with A the accumulated alpha.  Marching stops early
once A exceeds 0.995 in every channel.  What lies behind is seen with
transmittance ``1 - A`` (the seed's ktrans).  Several volumes along a ray are
composited in the order the ray enters them.  Shadow rays are attenuated by the
same transmittance when the scene's `volume_shadows` is on.

A ray never takes more than MAX_STEPS steps through one volume: a chord longer
than MAX_STEPS * step is marched at chord / MAX_STEPS (same alpha law), so a
tiny step through a huge volume costs bounded time.

Built-in densities (constant, noise, turbulence) are marched by one numba
kernel per wavefront; a density that names a texture is marched in lock-step
over all rays with the texture's vectorised `value`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from .accel import T_INF, box_interval, sphere_interval
from .sampling import Dim, uniform
from .textures.noise import noise3, turbulence3

ALPHA_STOP = 0.995  # early termination: stop marching once every channel's alpha passes this
MAX_STEPS = 100_000  # per ray and volume: a longer chord is marched in chord / MAX_STEPS steps (no hung worker)
SEED_STEP = 0.01
# Density kinds for the kernel
_CONST, _NOISE, _TURB, _TEXTURE = 0, 1, 2, 3


@dataclass
class CompiledVolume:
    """A volume ready to march.  shape: 'sphere' (center, radius) or 'box' (lo, hi)."""

    index: int
    shape: str
    center: np.ndarray
    radius: float
    lo: np.ndarray
    hi: np.ndarray
    origin: np.ndarray  # object-space origin (the shape's centre)
    emission: np.ndarray
    absorption: np.ndarray
    density_scale: float
    density_offset: float
    falloff: int
    half: np.ndarray
    step: float
    kind: int
    const: float
    perm: np.ndarray
    A: np.ndarray
    b: np.ndarray
    frequency: float
    octaves: int
    lam: float
    omega: float
    texture: Any = None


def compile_volume(obj, index: int, scene, textures: list, tex_index: dict) -> CompiledVolume:
    """Return the CompiledVolume of a scene Volume model (object `index`)."""
    from .textures import compile_density

    shp = obj.shape
    if shp.type == "sphere":
        center = np.array(shp.center, np.float64)
        radius = float(shp.radius)
        lo, hi = center - radius, center + radius
    else:
        lo, hi = np.array(shp.min, np.float64), np.array(shp.max, np.float64)
        center, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
    if obj.emission is not None:
        emission = np.array(obj.emission, np.float64)
    elif obj.material is not None:
        em = scene.materials[obj.material].emissive
        emission = np.array(em if not isinstance(em, str) else (1.0, 1.0, 1.0), np.float64)
    else:
        emission = np.ones(3)
    absorption = np.array(obj.absorption if obj.absorption is not None else (1.0, 1.0, 1.0), np.float64)
    perm = np.zeros(512, np.int32)
    A, b = np.eye(3), np.zeros(3)
    freq, octaves, lam, omega, const = 1.0, 1, 2.0, 0.5, 0.0
    texture = None
    if isinstance(obj.density, str):
        kind = _TEXTURE
        texture = textures[tex_index[obj.density]]
    else:
        dens = compile_density(obj.density)
        if obj.density.type == "constant":
            kind, const = _CONST, float(obj.density.value)
        else:
            kind = _NOISE if obj.density.type == "noise" else _TURB
            perm, A, b, freq = dens.perm, dens.A, dens.b, dens.frequency
            if kind == _TURB:
                octaves, lam, omega = dens.octaves, dens.lam, dens.omega
    return CompiledVolume(index, shp.type, center, radius, lo, hi, center, emission, absorption,
                          float(obj.density_scale), float(obj.density_offset), int(obj.falloff == "smooth"),
                          np.ascontiguousarray((hi - lo) / 2 if shp.type == "box" else np.full(3, radius)),
                          float(obj.step), kind, const,
                          np.ascontiguousarray(perm, np.int32), np.ascontiguousarray(A, np.float64),
                          np.ascontiguousarray(b, np.float64), float(freq), int(octaves), float(lam), float(omega),
                          texture)


@njit(cache=True, inline="always")
def _density(kind, x, y, z, const, perm, A, b, freq, octaves, lam, omega):
    if kind == 0:
        return const
    qx = (A[0, 0] * x + A[0, 1] * y + A[0, 2] * z + b[0]) * freq
    qy = (A[1, 0] * x + A[1, 1] * y + A[1, 2] * z + b[1]) * freq
    qz = (A[2, 0] * x + A[2, 1] * y + A[2, 2] * z + b[2]) * freq
    if kind == 1:
        v = 0.5 * (noise3(qx, qy, qz, perm) + 1.0)
    else:
        v = turbulence3(qx, qy, qz, perm, octaves, lam, omega)
    return min(max(v, 0.0), 1.0)


@njit(cache=True, inline="always")
def _falloff(x, y, z, sphere, half):
    # 1 at the centre, 0 at the bounding shape: 1 - (r/R)^2 (box: the largest normalised axis)
    if sphere:
        r2 = (x * x + y * y + z * z) / (half[0] * half[0])
    else:
        r2 = max(abs(x) / half[0], abs(y) / half[1], abs(z) / half[2]) ** 2
    return max(0.0, 1.0 - r2)


@njit(cache=True)
def march_kernel(o, d, seg, jitter, origin, step0, kind, const, perm, A, b, freq, octaves, lam, omega,
                 dscale, offset, falloff, sphere, half, absorb, alpha_stop, max_steps, alpha_out):
    """March every ray through its segment seg[i] = (t0, t1); write accumulated alpha (n,3); return steps taken."""
    n = o.shape[0]
    steps = 0
    for i in range(n):
        t0 = seg[i, 0]
        t1 = seg[i, 1]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        if t1 > t0:
            step = max(step0, (t1 - t0) / max_steps)  # bounded work per ray, same alpha law at the longer step
            expo = step / 0.01
            t = t0 + jitter[i] * step
            while t < t1:
                x = o[i, 0] + t * d[i, 0] - origin[0]
                y = o[i, 1] + t * d[i, 1] - origin[1]
                z = o[i, 2] + t * d[i, 2] - origin[2]
                f = _density(kind, x, y, z, const, perm, A, b, freq, octaves, lam, omega) - offset
                if falloff:
                    f *= _falloff(x, y, z, sphere, half)
                f *= dscale
                steps += 1
                if f > 0.0:
                    s0 = 1.0 - min(f * absorb[0], 1.0)
                    s1 = 1.0 - min(f * absorb[1], 1.0)
                    s2 = 1.0 - min(f * absorb[2], 1.0)
                    ai0 = 1.0 - s0 ** expo
                    ai1 = 1.0 - s1 ** expo
                    ai2 = 1.0 - s2 ** expo
                    a0 += (1.0 - a0) * ai0  # OVER, front to back
                    a1 += (1.0 - a1) * ai1
                    a2 += (1.0 - a2) * ai2
                    if a0 > alpha_stop and a1 > alpha_stop and a2 > alpha_stop:
                        break
                t += step
        alpha_out[i, 0] = a0
        alpha_out[i, 1] = a1
        alpha_out[i, 2] = a2
    return steps


def segments(vol: CompiledVolume, o: np.ndarray, d: np.ndarray, t_hi: np.ndarray) -> np.ndarray:
    """Return (n,2) [enter, exit] of rays through the volume's bounding shape, within [0, t_hi]."""
    lo = np.zeros(len(o))
    hi = np.minimum(t_hi, T_INF)
    if vol.shape == "sphere":
        return sphere_interval(np.ascontiguousarray(o), np.ascontiguousarray(d), vol.center, vol.radius, lo, hi)
    return box_interval(np.ascontiguousarray(o), np.ascontiguousarray(d), vol.lo, vol.hi, lo, hi)


def march(vol: CompiledVolume, o: np.ndarray, d: np.ndarray, seg: np.ndarray, jitter: np.ndarray,
          stats: Counter) -> np.ndarray:
    """Return (n,3) accumulated alpha of rays marched through `vol` along their segments."""
    n = len(o)
    alpha = np.zeros((n, 3))
    if vol.kind != _TEXTURE:
        stats["volume_steps"] += int(march_kernel(
            np.ascontiguousarray(o), np.ascontiguousarray(d), np.ascontiguousarray(seg), jitter, vol.origin,
            vol.step, vol.kind, vol.const, vol.perm, vol.A, vol.b, vol.frequency, vol.octaves, vol.lam, vol.omega,
            vol.density_scale, vol.density_offset, vol.falloff, vol.shape == "sphere", vol.half, vol.absorption,
            ALPHA_STOP, float(MAX_STEPS), alpha))
        return alpha
    # A texture density: all rays advance in lock-step, the texture evaluated over the live ones.
    from .textures import TextureContext

    step = np.maximum(vol.step, (seg[:, 1] - seg[:, 0]) / MAX_STEPS)  # bounded work per ray
    expo = (step / SEED_STEP)[:, None]
    t = seg[:, 0] + jitter * step
    live = np.nonzero(t < seg[:, 1])[0]
    while len(live):
        x = o[live] + d[live] * t[live, None] - vol.origin
        f = np.maximum(vol.texture.value(TextureContext.from_points(x)) - vol.density_offset, 0.0)
        if vol.falloff:
            if vol.shape == "sphere":
                r2 = (x * x).sum(axis=1) / vol.radius ** 2
            else:
                r2 = (np.abs(x) / vol.half).max(axis=1) ** 2
            f *= np.maximum(0.0, 1.0 - r2)
        f = f * vol.density_scale
        stats["volume_steps"] += len(live)
        a_i = 1.0 - np.power(1.0 - np.clip(f[:, None] * vol.absorption, 0.0, 1.0), expo[live])
        alpha[live] += (1.0 - alpha[live]) * a_i
        t[live] += step[live]
        keep = (t[live] < seg[live, 1]) & ~(alpha[live] > ALPHA_STOP).all(axis=1)
        live = live[keep]
    return alpha


def _composite(cs, o, d, t_hi, key, stats, want_color: bool):
    """Return (colour (n,3) or None, transmittance (n,3)) of all volumes along the rays, in entry order."""
    n = len(o)
    vols = cs.volumes
    nv = len(vols)
    alphas = np.zeros((nv, n, 3))
    enter = np.full((n, nv), np.inf)
    for k, vol in enumerate(vols):
        seg = segments(vol, o, d, t_hi)
        has = np.nonzero(seg[:, 1] > seg[:, 0])[0]
        if not len(has):
            continue
        jitter = uniform(key[has], Dim.VOLUME + 16 * k) if key is not None else np.full(len(has), 0.5)
        alphas[k, has] = march(vol, o[has], d[has], seg[has], jitter, stats)
        enter[has, k] = seg[has, 0]
    T = np.ones((n, 3))
    C = np.zeros((n, 3)) if want_color else None
    order = np.argsort(enter, axis=1) if nv > 1 else np.zeros((n, 1), np.int64)
    rows = np.arange(n)
    for j in range(nv):
        k = order[:, j]
        a = alphas[k, rows]
        if want_color:
            C += T * a * np.stack([v.emission for v in vols])[k]
        T *= 1.0 - a
    return C, T


def volume_stage(cs, rays, t_hit: np.ndarray, stats: Counter) -> tuple[np.ndarray, np.ndarray]:
    """Return (emitted (n,3), throughput (n,3)): the media's light in front of each ray's hit, already times the
    ray's throughput, and the throughput attenuated by the media's transmittance."""
    stats["stage_volume"] += 1
    C, T = _composite(cs, rays.o, rays.d, t_hit, rays.key, stats, True)
    return rays.w * C, rays.w * T


def transmittance(cs, o: np.ndarray, d: np.ndarray, tmax: np.ndarray, stats: Counter) -> np.ndarray:
    """Return (n,3) transmittance of the volumes along shadow rays (o, d) up to tmax (no jitter)."""
    stats["volume_shadow_rays"] += len(o)
    _, T = _composite(cs, o, d, tmax, None, stats, False)
    return T


def analytic_alpha(density: float, density_scale: float, length: float, step: float) -> float:
    """Return the accumulated alpha of a constant density over `length` marched at `step` (the test oracle)."""
    a_i = 1.0 - (1.0 - min(density * density_scale, 1.0)) ** (step / SEED_STEP)
    return 1.0 - (1.0 - a_i) ** (length / step)
