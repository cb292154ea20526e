#!/usr/bin/env python3
"""Minimal glTF 2.0 -> Mitsuba 3 scene converter, for an independent path-traced reference.

Only what hemirad itself models is converted:

* every TRIANGLES primitive (mode 4, the default) of every mesh instanced by a node of the default
  scene, with its node's world transform (TRS or `matrix`, composed through the parent chain) baked
  into world-space vertex positions. Other primitive modes are skipped (and counted). No vertex
  normals are passed, so Mitsuba shades with the geometric normal given by the winding
  (counter-clockwise = front, as in glTF; a world transform with negative determinant reverses the
  winding, as the glTF spec requires, so the indices are flipped for it);
* materials: `pbrMetallicRoughness.baseColorFactor` RGB -> `diffuse` reflectance (alpha, metallic,
  roughness and textures ignored; a primitive without material gets glTF's default base colour 1);
  `emissiveFactor` x `KHR_materials_emissive_strength.emissiveStrength` -> `area` emitter radiance
  (W m^-2 sr^-1 per linear RGB channel);
* sidedness: Mitsuba's `diffuse` and `area` are one-sided (front = side the geometric normal points
  to), matching single-sided glTF materials (the back is black but occludes). For `doubleSided`
  materials the BSDF is wrapped in `twosided`. LIMITATION: Mitsuba's area emitter stays one-sided, so
  a doubleSided emissive material emits only from its front face here (hemirad emits on both sides);
* the camera: the first node carrying a perspective camera (or the one chosen with `camera=`) ->
  `perspective` sensor with fov_axis 'y' and yfov in degrees. glTF cameras look down local -Z with +Y
  up and +X to the image right; Mitsuba's sensor looks down local +Z with +Y up and local +X to the
  image LEFT. The two local frames differ by a 180-degree rotation about Y (x -> -x, z -> -z, a proper
  rotation, so nothing is mirrored): to_world = world(node) * diag(-1, 1, -1). Any scale in the
  camera's world transform is removed (columns normalised);
* `KHR_lights_punctual` directional lights -> `directional` emitters, `irradiance` = colour x
  intensity (hemirad takes glTF's lux as W m^-2 on a surface facing the light, so both are the same
  number) travelling along the node's world -Z; point and spot lights are not converted;
* `sky=L` (a float or an RGB triple; not part of glTF: hemirad's `--sky L`) -> a `constant`
  emitter of radiance L over the whole sphere of directions;
* film: `hdrfilm` with a `box` reconstruction filter (radius 0.5: every sample lands in exactly one
  pixel, so a pixel is the average over its square footprint, like hemirad's supersampling),
  pixel_format 'rgb', image row 0 = top of the image;
* integrator: `path` with max_depth = -1 (unbounded; Russian roulette from depth 5 keeps it finite
  and unbiased) unless overridden.

Buffers may be embedded `data:` URIs (base64) or external files resolved relative to the .gltf
(percent-encoded URIs are decoded). .glb, sparse accessors and textures are not supported.

Use as a module (call `mi.set_variant(...)` first; the meshes are built for the current variant):

    import mitsuba as mi; mi.set_variant('llvm_ad_rgb')
    import gltf_to_mitsuba as g2m
    scene = mi.load_dict(g2m.scene_dict('scenes/cornell.gltf', width=256, height=256))

or as a CLI that prints a summary and optionally renders a quick preview:

    python tests/pathtrace/gltf_to_mitsuba.py scenes/cornell.gltf --render /tmp/preview.exr --spp 64
"""
from __future__ import annotations

import argparse
import base64
import json
import math
import os
import sys
import urllib.parse
from dataclasses import dataclass, field

import numpy as np

# ----------------------------------------------------------------------------------------------
# glTF parsing (pure json + numpy; no Mitsuba needed)
# ----------------------------------------------------------------------------------------------

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
TRIANGLES = 4


class GltfError(Exception):
    pass


def _load_buffer(buf: dict, base_dir: str) -> bytes:
    uri = buf.get("uri")
    if uri is None:
        raise GltfError("buffer without uri (GLB binary chunk) is not supported")
    if uri.startswith("data:"):
        header, _, payload = uri.partition(",")
        if ";base64" in header:
            data = base64.b64decode(payload)
        else:
            data = urllib.parse.unquote_to_bytes(payload)
    else:
        path = os.path.join(base_dir, urllib.parse.unquote(uri))
        with open(path, "rb") as f:
            data = f.read()
    n = buf.get("byteLength")
    if n is not None and len(data) < n:
        raise GltfError(f"buffer {uri[:40]!r} has {len(data)} bytes, byteLength says {n}")
    return data


def read_accessor(doc: dict, buffers: list[bytes], index: int) -> np.ndarray:
    """Returns accessor `index` as an (count, ncomp) array (normalised ints -> float)."""
    acc = doc["accessors"][index]
    if "sparse" in acc:
        raise GltfError(f"accessor {index}: sparse accessors are not supported")
    dtype = np.dtype(_COMPONENT[acc["componentType"]]).newbyteorder("<")
    ncomp = _NCOMP[acc["type"]]
    count = acc["count"]
    if "bufferView" not in acc:
        return np.zeros((count, ncomp), dtype=dtype)
    view = doc["bufferViews"][acc["bufferView"]]
    data = buffers[view["buffer"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    elem = dtype.itemsize * ncomp
    stride = view.get("byteStride") or elem
    if count == 0:
        return np.zeros((0, ncomp), dtype=dtype)
    end = start + stride * (count - 1) + elem
    if end > view.get("byteOffset", 0) + view["byteLength"] or end > len(data):
        raise GltfError(f"accessor {index} runs past its bufferView/buffer")
    raw = np.frombuffer(data, dtype=np.uint8, count=end - start, offset=start)
    if stride == elem:
        out = raw.view(dtype).reshape(count, ncomp)
    else:
        rows = np.lib.stride_tricks.as_strided(raw, shape=(count, elem), strides=(stride, 1))
        out = np.ascontiguousarray(rows).view(dtype).reshape(count, ncomp)
    if acc.get("normalized") and dtype.kind in "iu":
        info = np.iinfo(dtype)
        out = np.maximum(out.astype(np.float64) / info.max, -1.0)
    return out


def quat_to_mat3(q) -> np.ndarray:
    x, y, z, w = (float(c) for c in q)
    n = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def node_local_matrix(node: dict) -> np.ndarray:
    """4x4 local transform of a node: `matrix` (column-major) or T * R * S."""
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
    m = np.eye(4)
    s = np.array(node.get("scale", [1.0, 1.0, 1.0]), dtype=np.float64)
    m[:3, :3] = quat_to_mat3(node.get("rotation", [0.0, 0.0, 0.0, 1.0])) * s[None, :]
    m[:3, 3] = node.get("translation", [0.0, 0.0, 0.0])
    return m


@dataclass
class Primitive:
    name: str
    positions: np.ndarray  # (n, 3) float64 world space
    faces: np.ndarray  # (m, 3) uint32, counter-clockwise = front
    reflectance: tuple  # linear RGB
    emission: tuple  # radiance RGB (0,0,0 if none)
    double_sided: bool
    material_name: str


@dataclass
class CameraInfo:
    name: str
    world: np.ndarray  # 4x4 node world transform (glTF convention: looks down local -Z)
    yfov: float  # radians
    aspect: float | None
    znear: float
    zfar: float | None


@dataclass
class GltfScene:
    primitives: list = field(default_factory=list)
    cameras: list = field(default_factory=list)
    # (irradiance RGB, unit direction of travel) per directional light
    suns: list = field(default_factory=list)
    skipped_primitives: int = 0


def _material(doc: dict, index):
    if index is None:
        return (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), False, "(default)"
    m = doc["materials"][index]
    bc = m.get("pbrMetallicRoughness", {}).get("baseColorFactor", [1.0, 1.0, 1.0, 1.0])
    ef = m.get("emissiveFactor", [0.0, 0.0, 0.0])
    strength = m.get("extensions", {}).get("KHR_materials_emissive_strength", {}).get("emissiveStrength", 1.0)
    emission = tuple(float(c) * float(strength) for c in ef)
    return tuple(float(c) for c in bc[:3]), emission, bool(m.get("doubleSided", False)), m.get("name", f"material{index}")


def load_gltf(path: str, scene_index: int | None = None) -> GltfScene:
    """Parses a .gltf file into world-space triangle primitives and cameras."""
    with open(path, "r", encoding="utf-8") as f:
        doc = json.load(f)
    base_dir = os.path.dirname(os.path.abspath(path))
    buffers = [_load_buffer(b, base_dir) for b in doc.get("buffers", [])]
    nodes = doc.get("nodes", [])

    if scene_index is None:
        scene_index = doc.get("scene", 0 if doc.get("scenes") else None)
    if scene_index is not None and doc.get("scenes"):
        roots = doc["scenes"][scene_index].get("nodes", [])
    else:  # no scenes: every node that is nobody's child is a root
        children = {c for n in nodes for c in n.get("children", [])}
        roots = [i for i in range(len(nodes)) if i not in children]

    out = GltfScene()
    stack = [(r, np.eye(4)) for r in reversed(roots)]
    visiting = set()
    while stack:
        ni, parent = stack.pop()
        if ni in visiting:
            raise GltfError(f"node {ni} is reached twice (cycle or shared child)")
        visiting.add(ni)
        node = nodes[ni]
        world = parent @ node_local_matrix(node)
        for c in reversed(node.get("children", [])):
            stack.append((c, world))
        nname = node.get("name", f"node{ni}")

        if "mesh" in node:
            mesh = doc["meshes"][node["mesh"]]
            flip = np.linalg.det(world[:3, :3]) < 0
            for pi, prim in enumerate(mesh.get("primitives", [])):
                if prim.get("mode", TRIANGLES) != TRIANGLES:
                    out.skipped_primitives += 1
                    continue
                pos = read_accessor(doc, buffers, prim["attributes"]["POSITION"]).astype(np.float64)
                if "indices" in prim:
                    idx = read_accessor(doc, buffers, prim["indices"]).reshape(-1).astype(np.int64)
                else:
                    idx = np.arange(len(pos), dtype=np.int64)
                idx = idx[: len(idx) // 3 * 3].reshape(-1, 3)
                if len(idx) and (idx.max() >= len(pos) or idx.min() < 0):
                    raise GltfError(f"{nname}: index out of range")
                if flip:
                    idx = idx[:, ::-1]
                wpos = pos @ world[:3, :3].T + world[:3, 3]
                # drop degenerate (zero-area) triangles, which Mitsuba would otherwise carry along
                e1 = wpos[idx[:, 1]] - wpos[idx[:, 0]]
                e2 = wpos[idx[:, 2]] - wpos[idx[:, 0]]
                area2 = np.linalg.norm(np.cross(e1, e2), axis=1)
                idx = idx[area2 > 0]
                if len(idx) == 0:
                    continue
                refl, emis, ds, mname = _material(doc, prim.get("material"))
                out.primitives.append(Primitive(
                    name=f"{nname}.{mesh.get('name', 'mesh')}.{pi}", positions=wpos,
                    faces=idx.astype(np.uint32), reflectance=refl, emission=emis, double_sided=ds,
                    material_name=mname))

        light = node.get("extensions", {}).get("KHR_lights_punctual", {}).get("light")
        if light is not None:
            lt = doc["extensions"]["KHR_lights_punctual"]["lights"][light]
            if lt.get("type") == "directional":
                e = [c * float(lt.get("intensity", 1.0)) for c in lt.get("color", [1.0, 1.0, 1.0])]
                d = -world[:3, 2]
                out.suns.append((tuple(e), tuple((d / np.linalg.norm(d)).tolist())))

        if "camera" in node:
            cam = doc["cameras"][node["camera"]]
            if cam.get("type") == "perspective":
                p = cam["perspective"]
                out.cameras.append(CameraInfo(
                    name=cam.get("name", nname), world=world, yfov=float(p["yfov"]),
                    aspect=p.get("aspectRatio"), znear=float(p.get("znear", 0.01)), zfar=p.get("zfar")))
    return out


def camera_to_world(world: np.ndarray) -> np.ndarray:
    """Mitsuba sensor to_world from a glTF camera node's world matrix (scale removed)."""
    m = np.array(world, dtype=np.float64)
    r = m[:3, :3]
    norms = np.linalg.norm(r, axis=0)
    if np.any(norms == 0):
        raise GltfError("camera world transform is singular")
    r = r / norms
    out = np.eye(4)
    # glTF local (right, up, back) -> Mitsuba local (left, up, forward): rotate 180 deg about Y.
    out[:3, :3] = r @ np.diag([-1.0, 1.0, -1.0])
    out[:3, 3] = m[:3, 3]
    return out


# ----------------------------------------------------------------------------------------------
# Mitsuba scene construction
# ----------------------------------------------------------------------------------------------

def _mi():
    import mitsuba as mi
    if mi.variant() is None:
        mi.set_variant("scalar_rgb")
    return mi


def make_mesh(prim: Primitive, black: bool = False):
    """One mi.Mesh for a primitive, with its BSDF (and area emitter) attached."""
    mi = _mi()

    refl = [0.0, 0.0, 0.0] if black else list(prim.reflectance)
    bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": refl}}
    if prim.double_sided:
        bsdf = {"type": "twosided", "material": bsdf}
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    if max(prim.emission) > 0:
        props["emitter"] = mi.load_dict({"type": "area", "radiance": {"type": "rgb", "value": list(prim.emission)}})
    mesh = mi.Mesh(prim.name, len(prim.positions), len(prim.faces), props,
                   has_vertex_normals=False, has_vertex_texcoords=False)
    params = mi.traverse(mesh)
    # flat (x0, y0, z0, x1, ...) buffers of the variant's own dynamic array types
    vt, ft = type(params["vertex_positions"]), type(params["faces"])
    params["vertex_positions"] = vt(np.ascontiguousarray(prim.positions, dtype=np.float32).reshape(-1))
    params["faces"] = ft(np.ascontiguousarray(prim.faces, dtype=np.uint32).reshape(-1))
    params.update()
    return mesh


def scene_dict(path: str | None = None, width: int = 256, height: int = 256, spp: int = 256,
               max_depth: int = -1, black: bool = False, camera: int = 0, scene: GltfScene | None = None,
               sampler: str = "independent", sky=None) -> dict:
    """Mitsuba scene dict for a glTF file (or an already parsed GltfScene).

    black=True sets every BSDF reflectance to 0 (emitters unchanged): the render then holds only the
    directly visible emitters (the "direct light mask")."""
    mi = _mi()
    g = scene if scene is not None else load_gltf(path)
    if not g.cameras:
        raise GltfError("no perspective camera in the glTF scene")
    cam = g.cameras[camera]
    d = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(max_depth)},
        "sensor": {
            "type": "perspective",
            "fov_axis": "y",
            "fov": math.degrees(cam.yfov),
            "near_clip": cam.znear,
            "far_clip": float(cam.zfar) if cam.zfar else 1e4,
            "to_world": mi.ScalarTransform4f(camera_to_world(cam.world).tolist()),
            "sampler": {"type": sampler, "sample_count": int(spp)},
            "film": {
                "type": "hdrfilm",
                "width": int(width),
                "height": int(height),
                "pixel_format": "rgb",
                "component_format": "float32",
                "rfilter": {"type": "box"},
            },
        },
    }
    for i, prim in enumerate(g.primitives):
        d[f"shape_{i:04d}"] = make_mesh(prim, black=black)
    for i, (e, direction) in enumerate(g.suns):
        d[f"sun_{i}"] = {"type": "directional", "direction": list(direction),
                         "irradiance": {"type": "rgb", "value": list(e)}}
    if sky is not None:
        value = [float(sky)] * 3 if np.isscalar(sky) else [float(c) for c in sky]
        d["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": value}}
    return d


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("gltf")
    ap.add_argument("--variant", default="scalar_rgb")
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--max-depth", type=int, default=-1)
    ap.add_argument("--black", action="store_true", help="all BSDF reflectances 0 (direct-light mask)")
    ap.add_argument("--sky", type=float, default=None, help="uniform sky radiance (a constant emitter)")
    ap.add_argument("--render", metavar="OUT", help="render a preview to OUT (.exr: linear; .png: sRGB)")
    a = ap.parse_args(argv)

    g = load_gltf(a.gltf)
    print(f"{len(g.primitives)} triangle primitives, {sum(len(p.faces) for p in g.primitives)} triangles, "
          f"{g.skipped_primitives} non-TRIANGLES primitives skipped, {len(g.cameras)} camera(s)")
    for p in g.primitives:
        lo, hi = p.positions.min(0), p.positions.max(0)
        print(f"  {p.name:28s} {len(p.faces):5d} tris  mat={p.material_name:10s} rho={tuple(round(c, 4) for c in p.reflectance)}"
              f"{'  Le=' + str(tuple(round(c, 4) for c in p.emission)) if max(p.emission) > 0 else ''}"
              f"{'  doubleSided' if p.double_sided else ''}  bbox={np.round(lo, 4).tolist()}..{np.round(hi, 4).tolist()}")
    for c in g.cameras:
        fwd = -c.world[:3, 2] / np.linalg.norm(c.world[:3, 2])
        print(f"  camera {c.name!r}: eye={np.round(c.world[:3, 3], 4).tolist()} forward={np.round(fwd, 4).tolist()} "
              f"yfov={math.degrees(c.yfov):.4f} deg aspect={c.aspect}")
    if a.render:
        import mitsuba as mi
        mi.set_variant(a.variant)
        sc = mi.load_dict(scene_dict(scene=g, width=a.width, height=a.height, spp=a.spp,
                                     max_depth=a.max_depth, black=a.black, sky=a.sky))
        img = mi.render(sc, spp=a.spp)
        bmp = mi.Bitmap(img)
        if a.render.lower().endswith(".png"):
            bmp = bmp.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, srgb_gamma=True)
        bmp.write(a.render)
        print(f"wrote {a.render}")


if __name__ == "__main__":
    sys.exit(main())
