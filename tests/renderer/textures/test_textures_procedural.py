"""Procedural textures through compile_texture: ramps, transforms, checker, derivatives, densities."""

import numpy as np
import pytest

from renderer.scene import (
    CheckerTexture,
    MarbleTexture,
    NoiseDensity,
    NoiseTexture,
    Transform,
    TurbulenceDensity,
    TurbulenceTexture,
    WoodTexture,
    ConstantDensity,
)
from renderer.textures import CompiledTexture, TextureContext, compile_density, compile_texture
from renderer.textures import noise as nz
from renderer.textures.procedural import forward_matrix, inverse_matrix

RNG = np.random.default_rng(314)
ALL = [
    NoiseTexture(type="noise", frequency=3.0, seed=4),
    TurbulenceTexture(type="turbulence", octaves=5, seed=2),
    WoodTexture(type="wood"),
    MarbleTexture(type="marble"),
    CheckerTexture(type="checker", space="object", frequency=4.0),
    CheckerTexture(type="checker", space="uv", frequency=4.0),
]


def ctx_for(p, uv=None, fp=None):
    n = len(p)
    uv = RNG.random((n, 2)) if uv is None else uv
    return TextureContext(p=p, uv=uv, dpdu=np.tile([1.0, 0, 0], (n, 1)), dpdv=np.tile([0, 1.0, 0], (n, 1)),
                          footprint=np.zeros(n), p_footprint=fp)


@pytest.mark.parametrize("model", ALL, ids=lambda m: f"{m.type}")
def test_protocol_shapes_and_ranges(model):
    tex = compile_texture(model, None, "textures.t")
    assert isinstance(tex, CompiledTexture)
    assert tex.uses_uv == (model.type == "checker" and model.space == "uv")
    p = RNG.uniform(-2, 2, (3000, 3))
    ctx = ctx_for(p)
    v = tex.value(ctx)
    c = tex.color(ctx)
    hu, hv = tex.height_derivatives(ctx)
    assert v.shape == (3000,) and c.shape == (3000, 3) and hu.shape == hv.shape == (3000,)
    assert v.min() >= 0 and v.max() <= 1 and v.std() > 0.05
    for a in (v, c, hu, hv):
        assert np.all(np.isfinite(a))
    # colour is the linear ramp between the two colours by the value
    c0, c1 = np.array(model.colors[0]), np.array(model.colors[1])
    assert np.allclose(c, c0 + v[:, None] * (c1 - c0))


def test_noise_texture_value_is_remapped_noise():
    model = NoiseTexture(type="noise", frequency=2.5, seed=9)
    p = RNG.uniform(-3, 3, (1000, 3))
    v = compile_texture(model, None, "t").value(ctx_for(p))
    assert np.allclose(v, np.clip(0.5 * (nz.noise(2.5 * p, nz.make_lattice(9)) + 1), 0, 1))


def test_transform_is_inverse_applied():
    tr = Transform(scale=(2.0, 0.5, 1.0), rotate=(30.0, -45.0, 60.0), translate=(1.0, -2.0, 3.0))
    m, t = forward_matrix(tr)
    a, b = inverse_matrix(tr)
    q = RNG.normal(size=(100, 3))
    p = q @ m.T + t
    assert np.allclose(p @ a.T + b, q)
    plain = compile_texture(MarbleTexture(type="marble", seed=3), None, "t")
    moved = compile_texture(MarbleTexture(type="marble", seed=3, transform=tr), None, "t")
    # the moved texture at the moved point equals the plain one at the original point
    assert np.allclose(moved.value(ctx_for(p)), plain.value(ctx_for(q)), atol=1e-9)
    # rotation order: x first, then y, then z
    rx = Transform(rotate=(90.0, 0, 0))
    mx, _ = forward_matrix(rx)
    assert np.allclose(mx @ [0, 1.0, 0], [0, 0, 1.0])
    both, _ = forward_matrix(Transform(rotate=(90.0, 90.0, 0)))
    assert np.allclose(both @ [0, 1.0, 0], [1.0, 0, 0])  # y -> z (about x), then z -> x (about y)


def test_wood_axis_is_object_y_and_transform_rotates_it():
    wood = WoodTexture(type="wood", turbulence=0.0, ring_frequency=5.0)
    tex = compile_texture(wood, None, "t")
    p = RNG.normal(size=(200, 3))
    along_y = p + np.array([0, 3.0, 0])
    assert np.allclose(tex.value(ctx_for(p)), tex.value(ctx_for(along_y)))
    lying = compile_texture(WoodTexture(type="wood", turbulence=0.0, ring_frequency=5.0,
                                        transform=Transform(rotate=(0, 0, 90.0))), None, "t")
    along_x = p + np.array([3.0, 0, 0])  # the grain now runs along x
    assert np.allclose(lying.value(ctx_for(p)), lying.value(ctx_for(along_x)))


def test_uv_checker():
    tex = compile_texture(CheckerTexture(type="checker", frequency=4.0), None, "t")
    uv = np.array([[0.1, 0.1], [0.3, 0.1], [0.3, 0.3], [0.1, 0.3], [-0.1, 0.1]])
    v = tex.value(TextureContext.from_uv(uv))
    assert np.array_equal(v, [0, 1, 0, 1, 1])
    assert np.allclose(tex.color(TextureContext.from_uv(uv[:2])), [(0.9,) * 3, (0.1,) * 3])
    # box filtered over a large footprint -> the mean
    far = tex.value(TextureContext.from_uv(RNG.random((500, 2)), footprint=10.0))
    assert np.abs(far - 0.5).max() < 0.01
    # a footprint of one square straddling an edge blends evenly
    edge = tex.value(TextureContext.from_uv([[0.25, 0.125]], footprint=0.25))
    assert edge[0] == pytest.approx(0.5)


def test_object_checker_and_its_filtering():
    tex = compile_texture(CheckerTexture(type="checker", space="object", frequency=2.0), None, "t")
    p = np.array([[0.1, 0.1, 0.1], [0.6, 0.1, 0.1], [0.6, 0.6, 0.1], [0.6, 0.6, 0.6]])
    assert np.array_equal(tex.value(ctx_for(p)), [0, 1, 0, 1])
    far = tex.value(ctx_for(RNG.normal(size=(300, 3)), fp=np.full(300, 20.0)))
    assert np.abs(far - 0.5).max() < 0.01


def test_solid_height_derivatives_follow_the_chain_rule():
    # marble without turbulence: V = 0.5 + 0.5 sin(2 pi f x) -> dV/du = pi f cos(2 pi f x) * (dpdu . x)
    f = 3.0
    tex = compile_texture(MarbleTexture(type="marble", vein_frequency=f, turbulence=0.0), None, "t")
    p = RNG.uniform(-1, 1, (500, 3))
    dpdu = RNG.normal(size=(500, 3))
    dpdv = RNG.normal(size=(500, 3))
    ctx = TextureContext(p=p, uv=np.zeros((500, 2)), dpdu=dpdu, dpdv=dpdv, footprint=np.zeros(500))
    hu, hv = tex.height_derivatives(ctx)
    grad_x = np.pi * f * np.cos(2 * np.pi * f * p[:, 0])
    assert np.allclose(hu, grad_x * dpdu[:, 0], rtol=1e-3, atol=1e-3)
    assert np.allclose(hv, grad_x * dpdv[:, 0], rtol=1e-3, atol=1e-3)
    zero = TextureContext(p=p, uv=np.zeros((500, 2)), dpdu=np.zeros((500, 3)), dpdv=np.zeros((500, 3)),
                          footprint=np.zeros(500))
    assert np.all(tex.height_derivatives(zero)[0] == 0)


def test_uv_checker_height_derivatives_mark_edges():
    tex = compile_texture(CheckerTexture(type="checker", frequency=4.0), None, "t")
    hu, hv = tex.height_derivatives(TextureContext.from_uv([[0.25, 0.125], [0.125, 0.125]]))
    assert abs(hu[0]) > 1.0 and hu[1] == 0.0 and np.all(hv == 0.0)


def test_densities():
    p = RNG.uniform(-1, 1, (1000, 3))
    assert np.allclose(compile_density(ConstantDensity(type="constant", value=0.3)).value_at(p), 0.3)
    d = compile_density(TurbulenceDensity(type="turbulence", frequency=2.0, octaves=4, seed=5))
    expect = np.minimum(nz.turbulence(2.0 * p, nz.make_lattice(5), 4, 2.0, 0.5), 1.0)
    assert np.allclose(d.value_at(p), expect)
    assert d.perm.shape == (512,) and d.A.shape == (3, 3)
    n = compile_density(NoiseDensity(type="noise", seed=1))
    v = n.value_at(p)
    assert v.min() >= 0 and v.max() <= 1
