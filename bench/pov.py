"""Translate a Tessera scene (JSON) into an equivalent POV-Ray 3.7 scene.

What maps: spheres, planes, boxes, meshes (inline or OBJ; per-vertex uvs -> mesh2 uv_vectors),
point / directional / spherical area lights (POV lights have no falloff, like Tessera's
default "none"), the classic finish (ambient, diffuse, Phong specular -> `phong`/`phong_size`,
emissive -> `emission`, reflect -> `reflection`, transmit -> pigment transmit + `interior { ior }`),
image textures (uv-mapped on meshes, spherical `map_type 1` on spheres, planar otherwise),
image bump maps (`bump_map`, uv-mapped), checker, wood (POV's wood pattern with turbulence, its
axis turned from z to Tessera's y), marble, noise (bozo) and turbulence (granite) textures, and
volumes as emitting + absorbing `media` in a hollow container (density from POV's granite
pattern for turbulence).  Not mapped: Phong-lobe glossy reflection / translucency (POV-Ray has
none): callers drop `glossy`/`translucent` from both renderers' versions before comparing.

POV-Ray is left-handed: every z is negated, which mirrors the world and the handedness at once,
so the picture is the same.  The camera's `angle` is the horizontal field of view.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np


def _v(p) -> str:
    x, y, z = (float(c) for c in p)
    return f"<{x:.6g}, {y:.6g}, {-z:.6g}>"


def _rgb(c) -> str:
    if isinstance(c, (int, float)):
        c = (c, c, c)
    return f"rgb <{float(c[0]):.6g}, {float(c[1]):.6g}, {float(c[2]):.6g}>"


def _grey(c) -> float:
    if isinstance(c, (int, float)):
        return float(c)
    return float(sum(c) / 3.0)


def strip_lobes(doc: dict) -> dict:
    """Return a copy of the scene without glossy / translucent lobes (POV-Ray has no Phong lobes)."""
    import copy

    doc = copy.deepcopy(doc)
    for m in doc.get("materials", {}).values():
        m.pop("glossy", None)
        m.pop("translucent", None)
    return doc


class PovWriter:
    def __init__(self, doc: dict, base_dir: Path):
        self.doc = doc
        self.base = Path(base_dir)
        self.tex = doc.get("textures", {})
        self.notes: list[str] = []

    # ---------------------------------------------------------------- pigments
    def _transform(self, t: dict | None) -> str:
        if not t:
            return ""
        s = t.get("scale", (1, 1, 1))
        if isinstance(s, (int, float)):
            s = (s, s, s)
        r = t.get("rotate", (0, 0, 0))
        tr = t.get("translate", (0, 0, 0))
        # negate z and the rotation sense about x and y (mirror z)
        return (f" scale <{s[0]}, {s[1]}, {s[2]}> rotate <{-r[0]}, 0, 0> rotate <0, {-r[1]}, 0> rotate <0, 0, {r[2]}>"
                f" translate {_v(tr)}")

    def _image(self, t: dict) -> str:
        path = (self.base / t["file"]).resolve()
        interp = {"nearest": "", "bilinear": "interpolate 2", "trilinear": "interpolate 2"}[t.get("filter", "trilinear")]
        return f'png "{path}" {interp}'

    def pigment(self, value: Any, obj: dict) -> str:
        """A pigment for a colour or texture name, placed like Tessera places it on `obj`."""
        if not isinstance(value, str):
            return f"pigment {{ {_rgb(value)} }}"
        t = self.tex[value]
        kind = t["type"]
        centre = self._centre(obj)
        if kind == "image":
            su, sv = t.get("scale", (1, 1))
            ou, ov = t.get("offset", (0, 0))
            uvx = f" translate <{-ou}, {-ov}, 0> scale <{1 / su:.6g}, {1 / sv:.6g}, 1>"
            if obj["type"] == "mesh":
                return f"pigment {{ uv_mapping image_map {{ {self._image(t)} }}{uvx} }}"
            if obj["type"] == "sphere":
                return f"pigment {{ image_map {{ {self._image(t)} map_type 1 }} translate {_v(centre)} }}"
            return f"pigment {{ image_map {{ {self._image(t)} }} translate <-0.5, -0.5, 0> translate {_v(centre)} }}"
        c0, c1 = t.get("colors", ((0.9, 0.9, 0.9), (0.1, 0.1, 0.1)))
        place = self._transform(t.get("transform")) + (f" translate {_v(centre)}" if obj["type"] != "plane" else "")
        if kind == "checker":
            f = float(t.get("frequency", 8.0))
            if obj["type"] == "mesh":
                return f"pigment {{ uv_mapping checker {_rgb(c0)}, {_rgb(c1)} scale {1 / f:.6g} }}"
            return f"pigment {{ checker {_rgb(c0)}, {_rgb(c1)} scale {1 / f:.6g} translate <0.001, 0.001, 0.001> }}"
        if kind == "wood":
            rf = float(t.get("ring_frequency", 6.0))
            turb = float(t.get("turbulence", 0.8)) / rf
            octv = int(t.get("octaves", 5))
            return (f"pigment {{ wood turbulence {turb:.4g} octaves {octv} lambda 2 omega 0.5 ramp_wave "
                    f"color_map {{ [0 {_rgb(c0)}] [0.5 {_rgb(c1)}] [1 {_rgb(c0)}] }} scale {1 / rf:.6g} "
                    f"rotate <90, 0, 0>{place} }}")
        if kind == "marble":
            vf = float(t.get("vein_frequency", 4.0))
            return (f"pigment {{ marble turbulence {float(t.get('turbulence', 4.0)) / vf:.4g} octaves {int(t.get('octaves', 6))} "
                    f"color_map {{ [0 {_rgb(c0)}] [1 {_rgb(c1)}] }} scale {1 / vf:.6g}{place} }}")
        if kind == "noise":
            return (f"pigment {{ bozo color_map {{ [0 {_rgb(c0)}] [1 {_rgb(c1)}] }} "
                    f"scale {1 / float(t.get('frequency', 1.0)):.6g}{place} }}")
        if kind == "turbulence":
            return (f"pigment {{ granite color_map {{ [0 {_rgb(c0)}] [1 {_rgb(c1)}] }} "
                    f"scale {4 / float(t.get('frequency', 1.0)):.6g}{place} }}")
        raise ValueError(f"texture type {kind} has no POV-Ray translation")

    def _centre(self, obj: dict):
        if obj["type"] == "sphere":
            return obj["center"]
        if obj["type"] == "box":
            return [(a + b) / 2 for a, b in zip(obj["min"], obj["max"])]
        if obj["type"] == "plane":
            return obj["point"]
        return (0, 0, 0)

    # ---------------------------------------------------------------- materials
    def texture(self, mname: str, obj: dict) -> str:
        m = self.doc["materials"][mname]
        diffuse = m.get("diffuse", (0.8, 0.8, 0.8))
        transmit = m.get("transmit", 0.0)
        tr = 0.0 if isinstance(transmit, str) else _grey(transmit)
        pig = self.pigment(diffuse, obj)
        if tr > 0:
            if isinstance(diffuse, str):
                self.notes.append(f"{mname}: textured transmitting material approximated")
            else:
                # POV scales a transmitting surface's local shading by (1 - transmit); undo it
                d = diffuse if not isinstance(diffuse, (int, float)) else (diffuse,) * 3
                k = 1.0 / max(1e-6, 1.0 - tr)
                pig = f"pigment {{ rgbt <{d[0] * k:.6g}, {d[1] * k:.6g}, {d[2] * k:.6g}, {tr:.6g}> }}"
        amb = self.doc.get("ambient", (0, 0, 0))
        fin = [f"ambient {_rgb(amb)}", "diffuse 1"]
        em = m.get("emissive", (0, 0, 0))
        if not isinstance(em, str) and _grey(em) > 0 and not isinstance(diffuse, str) and tr == 0:
            # POV multiplies emission by the pigment: white pigment, diffuse as a scalar amount
            kd = _grey(diffuse)
            pig = "pigment { rgb 1 }"
            fin = [f"ambient {_rgb([a * kd for a in (amb if not isinstance(amb, (int, float)) else (amb,) * 3)])}",
                   f"diffuse {kd:.6g}"]
        spec = m.get("specular", (0, 0, 0))
        if not isinstance(spec, str) and _grey(spec) > 0:
            fin.append(f"phong {_grey(spec):.6g} phong_size {float(m.get('shininess', 20.0)):.6g}")
        if not isinstance(em, str) and _grey(em) > 0:
            fin.append(f"emission {_rgb(em)}")
        refl = m.get("reflect", (0, 0, 0))
        if not isinstance(refl, str) and _grey(refl) > 0:
            fin.append(f"reflection {{ {_rgb(refl)} }}")
        out = f"texture {{ {pig} finish {{ {' '.join(fin)} }}"
        if m.get("bump"):
            b = m["bump"]
            bt = self.tex[b["texture"]]
            if bt["type"] == "image" and obj["type"] == "mesh":
                out += f" normal {{ uv_mapping bump_map {{ {self._image(bt)} bump_size {float(b.get('scale', 1.0)) * 2:.4g} }} }}"
            else:
                out += f" normal {{ granite {float(b.get('scale', 1.0)) * 0.3:.3g} scale 0.3 }}"
        out += " }"
        if tr > 0:
            out += f" interior {{ ior {float(m.get('ior', 1.5)):.6g} }}"
        return out

    # ---------------------------------------------------------------- objects
    def mesh(self, obj: dict) -> str:
        from renderer import meshes

        if obj.get("vertices") is not None:
            v = np.array(obj["vertices"], float)
            f = np.array(obj["triangles"], int)
            uv = np.array(obj["uvs"], float) if obj.get("uvs") else None
        else:
            data = meshes.parse_obj((self.base / obj["file"]).read_text())
            v, f, uv = data.vertices, data.triangles, data.uvs
        if obj.get("transform"):
            from renderer.scene import Transform

            m = meshes.transform_matrix(Transform(**obj["transform"]))
            v = meshes.apply_points(m, v)
        lines = ["mesh2 {", f"  vertex_vectors {{ {len(v)},"]
        lines.append(",\n".join(f"    <{a:.6g},{b:.6g},{-c:.6g}>" for a, b, c in v) + " }")
        if uv is not None:
            lines.append(f"  uv_vectors {{ {len(uv)},")
            lines.append(",\n".join(f"    <{a:.6g},{b:.6g}>" for a, b in uv) + " }")
        lines.append(f"  face_indices {{ {len(f)},")
        lines.append(",\n".join(f"    <{a},{b},{c}>" for a, b, c in f) + " }")
        if uv is not None:
            lines.append(f"  uv_indices {{ {len(f)},")
            lines.append(",\n".join(f"    <{a},{b},{c}>" for a, b, c in f) + " }")
        lines.append("  " + self.texture(obj["material"], obj))
        lines.append("}")
        return "\n".join(lines)

    def volume(self, obj: dict, media_samples: int) -> str:
        sh = obj["shape"]
        em = obj.get("emission")
        if em is None and obj.get("material"):
            em = self.doc["materials"][obj["material"]].get("emissive", (1, 1, 1))
        em = em or (1, 1, 1)
        scale = float(obj.get("density_scale", 0.06))
        sigma = -math.log(max(1e-9, 1.0 - scale)) / 0.01  # Tessera's alpha per 0.01 units as an extinction
        dens = obj.get("density", {"type": "constant", "value": 1.0})
        if isinstance(dens, str):
            dens = {"type": "turbulence"}
        if dens.get("type") == "constant":
            k = float(dens.get("value", 1.0))
            dpat = ""
            sigma *= k
        else:
            f = float(dens.get("frequency", 1.0))
            pat = "granite" if dens["type"] == "turbulence" else "bozo"
            c = self._centre(sh) if sh["type"] == "sphere" else [(a + b) / 2 for a, b in zip(sh["min"], sh["max"])]
            dpat = (f" density {{ {pat} scale {(4.0 if pat == 'granite' else 1.0) / f:.4g} "
                    f"{self._transform(dens.get('transform'))} translate {_v(c)} }}")
        emis = [e * sigma for e in (em if not isinstance(em, (int, float)) else (em,) * 3)]
        media = (f"media {{ method 3 intervals 1 samples {media_samples} absorption {sigma:.5g} "
                 f"emission {_rgb(emis)}{dpat} }}")
        if sh["type"] == "sphere":
            shape = f"sphere {{ {_v(sh['center'])}, {sh['radius']}"
        else:
            lo = list(sh["min"])
            hi = list(sh["max"])
            shape = f"box {{ {_v(lo)}, {_v(hi)}"
        return f"{shape} pigment {{ rgbt 1 }} hollow interior {{ {media} }} }}"

    def objects(self, media_samples: int) -> list[str]:
        out = []
        for obj in self.doc.get("objects", []):
            t = obj["type"]
            if t == "sphere":
                out.append(f"sphere {{ {_v(obj['center'])}, {obj['radius']} {self.texture(obj['material'], obj)} }}")
            elif t == "plane":
                n = np.array(obj["normal"], float)
                n /= np.linalg.norm(n)
                dist = float(np.dot(n, obj["point"]))
                out.append(f"plane {{ {_v(n)}, {dist:.6g} {self.texture(obj['material'], obj)} }}")
            elif t == "box":
                out.append(f"box {{ {_v(obj['min'])}, {_v(obj['max'])} {self.texture(obj['material'], obj)} }}")
            elif t == "mesh":
                out.append(self.mesh(obj))
            elif t == "volume":
                out.append(self.volume(obj, media_samples))
        return out

    def lights(self) -> list[str]:
        out = []
        for lt in self.doc.get("lights", []):
            if lt["type"] == "point":
                out.append(f"light_source {{ {_v(lt['position'])} color {_rgb(lt.get('color', (1, 1, 1)))} }}")
            elif lt["type"] == "directional":
                d = np.array(lt["direction"], float)
                d /= np.linalg.norm(d)
                out.append(f"light_source {{ {_v(-d * 1e5)} color {_rgb(lt.get('color', (1, 1, 1)))} parallel "
                           f"point_at <0, 0, 0> }}")
            elif lt["type"] == "area":
                c = lt["shape"]["center"]
                r = float(lt["shape"]["radius"])
                n = max(2, int(round(math.sqrt(int(lt.get("samples", 16))))))
                out.append(f"light_source {{ {_v(c)} color {_rgb(lt.get('color', (1, 1, 1)))} area_light "
                           f"<{2 * r}, 0, 0>, <0, 0, {2 * r}>, {n}, {n} circular orient jitter adaptive 1 }}")
        return out

    def camera(self) -> str:
        cam = self.doc.get("camera", {})
        im = self.doc.get("image", {"width": 640, "height": 480})
        w, h = im.get("width", 640), im.get("height", 480)
        aspect = w / h
        vfov = float(cam.get("fov", 40.0))
        hfov = 2 * math.degrees(math.atan(math.tan(math.radians(vfov) / 2) * aspect))
        pos = cam.get("position", (0, 0, 5))
        look = cam.get("look_at", (0, 0, 0))
        up = cam.get("up", (0, 1, 0))
        return (f"camera {{ perspective location {_v(pos)} sky {_v(up)} up y right x*{aspect:.6g} "
                f"angle {hfov:.6g} look_at {_v(look)} }}")

    def write(self, path: Path, media_samples: int = 12) -> Path:
        bg = self.doc.get("background", (0, 0, 0))
        md = int(self.doc.get("max_depth", 6))
        parts = ["// generated by bench/pov.py from a Tessera scene; z negated (POV-Ray is left-handed)",
                 f"global_settings {{ assumed_gamma 1.0 max_trace_level {md + 1} adc_bailout "
                 f"{float(self.doc.get('min_weight', 1e-3)):.3g} ambient_light rgb 1 }}",
                 f"background {{ {_rgb(bg)} }}", self.camera()] + self.lights() + self.objects(media_samples)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("\n".join(parts) + "\n")
        return path


EMPTY_SCENE = "global_settings { assumed_gamma 1.0 }\ncamera { location <0,0,-5> look_at <0,0,0> }\n"
