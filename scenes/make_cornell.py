#!/usr/bin/env python3
"""Writes scenes/cornell.gltf: the Cornell box from the Cornell Program of Computer Graphics'
"Cornell Box Data" page, as a self-contained glTF 2.0 file (buffer in a data: URI).

Geometry and camera are the published millimetre values, scaled to metres. The published light is
coplanar with the ceiling; like most renderers' copies it is lowered (here by 1 mm) so the two do not
overlap. Reflectances and the light's radiance are the RGB values of Mitsuba 3's `cornell_box()`
(derived from the measured spectra); emission is radiance (W m^-2 sr^-1), given as emissiveFactor x
KHR_materials_emissive_strength. Run: python3 scenes/make_cornell.py > scenes/cornell.gltf
"""
import base64
import json
import math
import struct
import sys

MM = 0.001
LIGHT_DROP_MM = 1.0

# name: (material, [quads]); each quad is 4 points in mm, as published.
OBJECTS = {
    "floor": ("white", [[(552.8, 0, 0), (0, 0, 0), (0, 0, 559.2), (549.6, 0, 559.2)]]),
    "ceiling": ("white", [[(556.0, 548.8, 0), (556.0, 548.8, 559.2), (0, 548.8, 559.2), (0, 548.8, 0)]]),
    "back_wall": ("white", [[(549.6, 0, 559.2), (0, 0, 559.2), (0, 548.8, 559.2), (556.0, 548.8, 559.2)]]),
    "right_wall": ("green", [[(0, 0, 559.2), (0, 0, 0), (0, 548.8, 0), (0, 548.8, 559.2)]]),
    "left_wall": ("red", [[(552.8, 0, 0), (549.6, 0, 559.2), (556.0, 548.8, 559.2), (556.0, 548.8, 0)]]),
    "short_block": ("white", [
        [(130.0, 165.0, 65.0), (82.0, 165.0, 225.0), (240.0, 165.0, 272.0), (290.0, 165.0, 114.0)],
        [(290.0, 0, 114.0), (290.0, 165.0, 114.0), (240.0, 165.0, 272.0), (240.0, 0, 272.0)],
        [(130.0, 0, 65.0), (130.0, 165.0, 65.0), (290.0, 165.0, 114.0), (290.0, 0, 114.0)],
        [(82.0, 0, 225.0), (82.0, 165.0, 225.0), (130.0, 165.0, 65.0), (130.0, 0, 65.0)],
        [(240.0, 0, 272.0), (240.0, 165.0, 272.0), (82.0, 165.0, 225.0), (82.0, 0, 225.0)],
    ]),
    "tall_block": ("white", [
        [(423.0, 330.0, 247.0), (265.0, 330.0, 296.0), (314.0, 330.0, 456.0), (472.0, 330.0, 406.0)],
        [(423.0, 0, 247.0), (423.0, 330.0, 247.0), (472.0, 330.0, 406.0), (472.0, 0, 406.0)],
        [(472.0, 0, 406.0), (472.0, 330.0, 406.0), (314.0, 330.0, 456.0), (314.0, 0, 456.0)],
        [(314.0, 0, 456.0), (314.0, 330.0, 456.0), (265.0, 330.0, 296.0), (265.0, 0, 296.0)],
        [(265.0, 0, 296.0), (265.0, 330.0, 296.0), (423.0, 330.0, 247.0), (423.0, 0, 247.0)],
    ]),
    "light": ("light", [[(343.0, 548.8 - LIGHT_DROP_MM, 227.0), (343.0, 548.8 - LIGHT_DROP_MM, 332.0),
                         (213.0, 548.8 - LIGHT_DROP_MM, 332.0), (213.0, 548.8 - LIGHT_DROP_MM, 227.0)]]),
}

WHITE = [0.885809, 0.698859, 0.666422]
MATERIALS = {
    "white": {"baseColorFactor": WHITE + [1.0]},
    "red": {"baseColorFactor": [0.570068, 0.0430135, 0.0443706, 1.0]},
    "green": {"baseColorFactor": [0.105421, 0.37798, 0.076425, 1.0]},
    "light": {"baseColorFactor": WHITE + [1.0], "emission": [18.387, 13.9873, 6.75357]},
}
ROOM_CENTRE = (278.0, 274.4, 279.6)


def sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def dot(a, b):
    return sum(x * y for x, y in zip(a, b))


def oriented(name, quad, centre):
    """Counter-clockwise from the side that must face the light: into the room for walls, out of
    the block for blocks, down for the light."""
    n = cross(sub(quad[1], quad[0]), sub(quad[2], quad[0]))
    mid = tuple(sum(c) / 4 for c in zip(*quad))
    if name == "light":
        want = (0.0, -1.0, 0.0)
    elif name.endswith("block"):
        want = sub(mid, centre)
    else:
        want = sub(ROOM_CENTRE, mid)
    return quad if dot(n, want) > 0 else quad[::-1]


def main():
    blob = bytearray()
    views, accessors, meshes, nodes = [], [], [], []
    mat_names = list(MATERIALS)
    for name, (mat, quads) in OBJECTS.items():
        pts = [p for q in quads for p in q]
        centre = tuple(sum(c) / len(pts) for c in zip(*pts))
        positions, indices = [], []
        for q in quads:
            q = oriented(name, q, centre)
            base = len(positions)
            positions += [tuple(c * MM for c in p) for p in q]
            indices += [base, base + 1, base + 2, base, base + 2, base + 3]
        pos_bytes = b"".join(struct.pack("<3f", *p) for p in positions)
        idx_bytes = b"".join(struct.pack("<H", i) for i in indices)
        for data, target in ((pos_bytes, 34962), (idx_bytes, 34963)):
            while len(blob) % 4:
                blob.append(0)
            views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data), "target": target})
            blob += data
        f32 = [struct.unpack("<f", struct.pack("<f", c))[0] for p in positions for c in p]
        accessors.append({
            "bufferView": len(views) - 2, "componentType": 5126, "count": len(positions), "type": "VEC3",
            "min": [min(f32[i::3]) for i in range(3)], "max": [max(f32[i::3]) for i in range(3)],
        })
        accessors.append({"bufferView": len(views) - 1, "componentType": 5123, "count": len(indices), "type": "SCALAR"})
        meshes.append({"name": name, "primitives": [{
            "attributes": {"POSITION": len(accessors) - 2}, "indices": len(accessors) - 1,
            "material": mat_names.index(mat)}]})
        nodes.append({"name": name, "mesh": len(meshes) - 1})

    materials = []
    for name, m in MATERIALS.items():
        out = {"name": name, "pbrMetallicRoughness": {"baseColorFactor": m["baseColorFactor"],
                                                       "metallicFactor": 0.0, "roughnessFactor": 1.0}}
        if "emission" in m:
            strength = max(m["emission"])
            out["emissiveFactor"] = [c / strength for c in m["emission"]]
            out["extensions"] = {"KHR_materials_emissive_strength": {"emissiveStrength": strength}}
        materials.append(out)

    yfov = 2.0 * math.atan(12.5 / 35.0)  # 35 mm lens on 25 mm film: 39.3077 degrees
    nodes.append({"name": "camera", "camera": 0, "translation": [0.278, 0.273, -0.800],
                  "rotation": [0.0, 1.0, 0.0, 0.0]})  # glTF cameras look down -z: turn to +z
    doc = {
        "asset": {"version": "2.0", "generator": "hemirad scenes/make_cornell.py",
                  "copyright": "Geometry and camera: Cornell Program of Computer Graphics, Cornell Box Data"},
        "extensionsUsed": ["KHR_materials_emissive_strength"],
        "scene": 0,
        "scenes": [{"name": "Cornell box", "nodes": list(range(len(nodes)))}],
        "nodes": nodes,
        "meshes": meshes,
        "materials": materials,
        "cameras": [{"name": "Cornell camera", "type": "perspective",
                     "perspective": {"yfov": yfov, "aspectRatio": 1.0, "znear": 0.01, "zfar": 10.0}}],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(blob),
                     "uri": "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode()}],
    }
    json.dump(doc, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
