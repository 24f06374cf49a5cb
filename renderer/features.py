"""The stages a compiled scene needs: a frozen record of booleans that every stage checks.

A stage a scene does not list is never entered (no Embree call without triangles,
no texture stage without textured materials, no volume stage without volumes...).
Asking for a feature that does not exist raises, so a typo cannot silently switch
a stage off.
"""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass(frozen=True)
class Features:
    """Which stages a scene uses."""

    triangles: bool = False  # meshes: Embree traversal
    analytic: bool = False  # spheres, planes, boxes: the numba intersectors
    reflection: bool = False  # some material reflects (or has a textured reflect)
    refraction: bool = False  # some material transmits
    glossy: bool = False  # a reflect lobe (glossy exponent)
    translucent: bool = False  # a transmit lobe
    textures: bool = False  # some material colour is a texture
    bump: bool = False  # some material is bump mapped
    specular: bool = False  # Phong highlights
    volumes: bool = False  # ray-marched media
    lights: bool = False  # any light (direct lighting and shadow rays)
    area_lights: bool = False  # sphere lights sampled over their cone
    depth_of_field: bool = False  # thin-lens camera
    smooth_normals: bool = False  # interpolated mesh normals

    @classmethod
    def of(cls, names) -> "Features":
        """Return the Features with exactly the named stages on (unknown names raise ValueError)."""
        names = set(names)
        unknown = names - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown features: {sorted(unknown)}")
        return cls(**{n: True for n in names})

    def names(self) -> frozenset[str]:
        """Return the names of the stages that are on."""
        return frozenset(f.name for f in fields(self) if getattr(self, f.name))

    def __contains__(self, name: str) -> bool:
        if name not in self.__dataclass_fields__:
            raise KeyError(f"unknown feature {name!r}")
        return bool(getattr(self, name))
