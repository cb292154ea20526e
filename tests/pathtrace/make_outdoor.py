#!/usr/bin/env python3
"""Writes scenes/outdoor.gltf: three blocks on a ground under one directional light (the sun).

The scene the sun and sky are checked with against Mitsuba (README.md, "Outdoor: sun and sky"):

* a 10 m x 10 m ground at y = 0 (grey, reflectance 0.5, single-sided, facing up);
* three blocks standing on it (open at the bottom, which the ground closes; single-sided, facing out):
  1 x 2 x 1 m (0.7, 0.3, 0.2), 1.5 x 1 x 1.5 m (0.3, 0.5, 0.7), a 0.8 m cube (0.8, 0.8, 0.8);
* a KHR_lights_punctual directional light of colour (1, 0.95, 0.85) and intensity 3, travelling
  along (0.45, -0.8, -0.4) (normalised): the sun about 53 degrees above the horizon;
* a perspective camera (yfov 0.7 rad, square) at (6, 4.5, 7) looking at (0, 0.5, 0).

Pure json + numpy; the buffer is embedded. Run from the repository root:

    python3 tests/pathtrace/make_outdoor.py scenes/outdoor.gltf

With `--area-light R,G,B` (W) the sun is replaced by a 2 m x 2 m emissive square 6 m above the
ground, facing down, emitting that power (radiance = power / (pi x 4 m^2)): the same scene lit by one
area light, for timing the sun and the sky against it (README.md, "Sun and sky").
"""
import argparse
import base64
import json
import math

import numpy as np


def frame(forward_z):
    """Columns x, y, z of a rotation whose local +Z is `forward_z` (unit), +Y as close to up as it gets."""
    z = forward_z / np.linalg.norm(forward_z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return x, y, z


def matrix(x, y, z, t):
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, t
    return [float(v) for v in m.T.reshape(-1)]  # glTF: column-major


def quad(o, u, v):
    """Corners o, o+u, o+u+v, o+v; front along u x v."""
    o, u, v = map(np.asarray, (o, u, v))
    return [o, o + u, o + u + v, o + v], [(0, 1, 2), (0, 2, 3)]


def block(x0, z0, sx, sy, sz):
    """The four walls and the top of a box standing on y = 0, facing out."""
    X, Y, Z = np.array([sx, 0, 0.0]), np.array([0, sy, 0.0]), np.array([0, 0, sz])
    o = np.array([x0, 0.0, z0])
    faces = [
        (o, Z, Y),          # x = x0, normal -x
        (o + X, Y, Z),      # x = x0 + sx, normal +x
        (o, Y, X),          # z = z0, normal -z
        (o + Z, X, Y),      # z = z0 + sz, normal +z
        (o + Y, Z, X),      # top, normal +y
    ]
    pos, tri = [], []
    for f in faces:
        p, t = quad(*f)
        base = len(pos)
        pos += p
        tri += [(a + base, b + base, c + base) for a, b, c in t]
    return pos, tri


def main(out, area_power=None):
    objects = [
        ("ground", quad([-5.0, 0.0, -5.0], [0.0, 0.0, 10.0], [10.0, 0.0, 0.0]), (0.5, 0.5, 0.5)),
        ("tall", block(-1.5, -1.0, 1.0, 2.0, 1.0), (0.7, 0.3, 0.2)),
        ("wide", block(0.8, 0.2, 1.5, 1.0, 1.5), (0.3, 0.5, 0.7)),
        ("cube", block(-0.6, 1.4, 0.8, 0.8, 0.8), (0.8, 0.8, 0.8)),
    ]
    emission = {}
    if area_power is not None:
        # Facing down: u x v = -y.
        objects.append(("light", quad([-1.0, 6.0, -1.0], [2.0, 0.0, 0.0], [0.0, 0.0, 2.0]), (0.0, 0.0, 0.0)))
        emission["light"] = [p / (math.pi * 4.0) for p in area_power]
    blob = bytearray()
    doc = {
        "asset": {"version": "2.0", "generator": "tests/pathtrace/make_outdoor.py"},
        "extensionsUsed": ["KHR_lights_punctual"],
        "extensions": {"KHR_lights_punctual": {"lights": [
            {"type": "directional", "color": [1.0, 0.95, 0.85], "intensity": 3.0, "name": "sun"}]}},
        "scene": 0, "scenes": [{"nodes": []}], "nodes": [], "meshes": [], "materials": [],
        "accessors": [], "bufferViews": [], "buffers": [],
        "cameras": [{"type": "perspective", "perspective": {"yfov": 0.7, "aspectRatio": 1.0, "znear": 0.05}}],
    }
    for name, (pos, tri), color in objects:
        p = np.asarray(pos, dtype=np.float32)
        i = np.asarray(tri, dtype=np.uint16).reshape(-1)
        for data, kind, comp, target in [(p, "VEC3", 5126, 34962), (i, "SCALAR", 5123, 34963)]:
            while len(blob) % 4:
                blob.append(0)
            view = {"buffer": 0, "byteOffset": len(blob), "byteLength": data.nbytes, "target": target}
            blob += data.tobytes()
            doc["bufferViews"].append(view)
            acc = {"bufferView": len(doc["bufferViews"]) - 1, "componentType": comp, "count": len(data),
                   "type": kind}
            if kind == "VEC3":
                acc["min"], acc["max"] = p.min(0).tolist(), p.max(0).tolist()
            doc["accessors"].append(acc)
        n = len(doc["accessors"])
        material = {"name": name, "pbrMetallicRoughness": {
            "baseColorFactor": [*color, 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0}}
        if name in emission:
            peak = max(emission[name])
            material["emissiveFactor"] = [c / peak for c in emission[name]]
            material["extensions"] = {"KHR_materials_emissive_strength": {"emissiveStrength": peak}}
            doc["extensionsUsed"].append("KHR_materials_emissive_strength")
        doc["materials"].append(material)
        doc["meshes"].append({"name": name, "primitives": [
            {"attributes": {"POSITION": n - 2}, "indices": n - 1, "material": len(doc["materials"]) - 1}]})
        doc["nodes"].append({"name": name, "mesh": len(doc["meshes"]) - 1})
    # The light travels along its node's -Z.
    d = np.array([0.45, -0.8, -0.4])
    if area_power is None:
        doc["nodes"].append({"name": "sun", "matrix": matrix(*frame(-d), [0.0, 6.0, 0.0]),
                             "extensions": {"KHR_lights_punctual": {"light": 0}}})
    else:
        del doc["extensions"]
        doc["extensionsUsed"].remove("KHR_lights_punctual")
    eye, target = np.array([6.0, 4.5, 7.0]), np.array([0.0, 0.5, 0.0])
    doc["nodes"].append({"name": "camera", "camera": 0, "matrix": matrix(*frame(eye - target), eye)})
    doc["scenes"][0]["nodes"] = list(range(len(doc["nodes"])))
    doc["buffers"].append({"byteLength": len(blob),
                           "uri": "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode()})
    with open(out, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="writes the outdoor test scene")
    ap.add_argument("out", nargs="?", default="scenes/outdoor.gltf")
    ap.add_argument("--area-light", metavar="R,G,B", help="replace the sun by an area light of this power (W)")
    a = ap.parse_args()
    main(a.out, None if a.area_light is None else [float(x) for x in a.area_light.split(",")])
