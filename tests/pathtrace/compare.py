#!/usr/bin/env python3
"""Compares a hemirad EXR with a path-traced reference EXR.

  compare.py CANDIDATE.exr REFERENCE.exr MASK.(exr|npy) [--json] [--diff-png OUT.png]
             [--by-surface SCENE.gltf] [--dilate N]

Both images are linear RGB radiance, row 0 = top, each pixel its footprint average; the candidate's
alpha (coverage) channel is ignored. Printed, over linear RGB (all three channels of every selected
pixel pooled):

  rel_l2      = ||c - r||_2 / ||r||_2
  brightness  = sum(c) / sum(r)       (also per channel)

(a) over all pixels and (b) over the pixels that do not see an emitter directly (mask == 0 in every
channel; --dilate N also drops pixels within N pixels of one, e.g. to skip the light's edges). The
reference's own Monte Carlo noise adds in quadrature: rel_l2^2 ~ bias^2 + noise^2, so a rel_l2 close
to the reference's noise (read from REFERENCE.json when present and printed) means "no measurable
difference".

--by-surface SCENE.gltf additionally classifies pixels by the glTF node seen through them (4x4 rays
per pixel from the glTF camera, numpy ray casting; a pixel counts for a node only if all 16 rays hit
it) and reports rel_l2 and brightness per node.

Exit status: 0 on success, 2 if the image sizes differ or an input is unreadable, 3 if the candidate
holds non-finite values.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def fail(code, msg):
    print(f"compare.py: error: {msg}", file=sys.stderr)
    sys.exit(code)


def read_rgb(path: str) -> np.ndarray:
    """(H, W, 3) float64 linear RGB of an EXR (R, G, B channels by name) or a .npy array."""
    if not os.path.exists(path):
        fail(2, f"{path}: no such file")
    if path.endswith(".npy"):
        a = np.load(path).astype(np.float64)
        if a.ndim == 2:
            a = a[..., None]
        return a[..., :3] if a.shape[-1] >= 3 else np.repeat(a[..., :1], 3, axis=-1)
    import mitsuba as mi
    if mi.variant() is None:
        mi.set_variant("scalar_rgb")
    try:
        bmp = mi.Bitmap(path)
    except Exception as e:  # noqa: BLE001
        fail(2, f"{path}: cannot read: {e}")
    names = [bmp.struct_()[i].name for i in range(bmp.channel_count())]
    a = np.array(bmp, dtype=np.float64)
    if a.ndim == 2:
        a = a[..., None]
    idx = []
    for want in ("R", "G", "B"):
        hits = [i for i, n in enumerate(names) if n.split(".")[-1].upper() == want]
        idx.append(hits[0] if hits else None)
    if None in idx:
        if a.shape[-1] in (1, 2):  # luminance (+alpha)
            return np.repeat(a[..., :1], 3, axis=-1)
        idx = [0, 1, 2]
    return a[..., idx]


def stats(c, r, sel):
    cs, rs = c[sel], r[sel]
    n = int(sel.sum())
    if n == 0:
        return {"pixels": 0}
    rn = float(np.linalg.norm(rs))
    return {
        "pixels": n,
        "rel_l2": float(np.linalg.norm(cs - rs) / rn) if rn > 0 else float("nan"),
        "brightness_ratio": float(cs.sum() / rs.sum()) if rs.sum() > 0 else float("nan"),
        "brightness_ratio_rgb": [float(cs[:, k].sum() / rs[:, k].sum()) if rs[:, k].sum() > 0 else float("nan")
                                 for k in range(3)],
        "mean_reference": [float(v) for v in rs.mean(0)],
        "mean_candidate": [float(v) for v in cs.mean(0)],
    }


def dilate(mask: np.ndarray, n: int) -> np.ndarray:
    out = mask.copy()
    for _ in range(n):
        m = out.copy()
        m[1:, :] |= out[:-1, :]
        m[:-1, :] |= out[1:, :]
        m[:, 1:] |= out[:, :-1]
        m[:, :-1] |= out[:, 1:]
        out = m
    return out


def surface_ids(gltf_path: str, width: int, height: int, sub: int = 4) -> tuple[np.ndarray, list[str]]:
    """(H, W) int array: index of the glTF node all sub x sub rays of the pixel hit first, or -1
    (mixed / background). Independent numpy ray caster from the glTF camera (looks down -Z)."""
    sys.path.insert(0, HERE)
    import gltf_to_mitsuba as g2m
    g = g2m.load_gltf(gltf_path)
    cam = g.cameras[0]
    names = []
    tris, owner = [], []
    for p in g.primitives:
        node = p.name.split(".")[0]
        if node not in names:
            names.append(node)
        tris.append(p.positions[p.faces])
        owner += [names.index(node)] * len(p.faces)
    tris = np.concatenate(tris)  # (T, 3, 3)
    owner = np.array(owner)
    rot = cam.world[:3, :3] / np.linalg.norm(cam.world[:3, :3], axis=0)
    eye = cam.world[:3, 3]
    t = math.tan(cam.yfov / 2)
    aspect = width / height
    off = (np.arange(sub) + 0.5) / sub
    ids = np.full((height, width), -1, dtype=np.int64)
    for y in range(height):  # one image row at a time: width * sub * sub rays
        px = (np.arange(width)[:, None] + off[None, :]).reshape(-1)  # (W*sub)
        py = y + off  # (sub)
        X, Y = np.meshgrid(px, py)  # (sub, W*sub)
        sx = (2 * X / width - 1) * t * aspect
        sy = (1 - 2 * Y / height) * t
        d = np.stack([sx, sy, -np.ones_like(sx)], -1).reshape(-1, 3) @ rot.T
        best = np.full(len(d), np.inf)
        hit = np.full(len(d), -1)
        for k, tri in enumerate(tris):  # Moller-Trumbore, both faces (backs occlude)
            e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
            pv = np.cross(d, e2)
            det = pv @ e1
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / det
                tv = eye - tri[0]
                u = (pv @ tv) * inv
                q = np.cross(tv, e1)
                v = (d @ q) * inv
                tt = (q @ e2) * inv
            ok = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (tt > 1e-6) & (tt < best)
            best[ok] = tt[ok]
            hit[ok] = owner[k]
        hit = hit.reshape(sub, width, sub).transpose(1, 0, 2).reshape(width, sub * sub)
        same = np.all(hit == hit[:, :1], axis=1)
        ids[y] = np.where(same, hit[:, 0], -1)
    return ids, names


def false_colour(c, r, lit, rng):
    """RGB uint8 image: relative luminance difference (c - r) / r, blue = candidate darker, red =
    brighter, white = equal, saturating at +-rng; pixels seeing the light are grey, background black."""
    w = np.array([0.2126, 0.7152, 0.0722])
    lc, lr = c @ w, r @ w
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(lr > 1e-6, (lc - lr) / lr, 0.0)
    s = np.clip(rel / rng, -1, 1)
    img = np.ones(c.shape[:2] + (3,))
    pos, neg = s > 0, s < 0
    img[pos, 1] -= s[pos]
    img[pos, 2] -= s[pos]
    img[neg, 0] += s[neg]
    img[neg, 1] += s[neg]
    img[lr <= 1e-6] = 0.0
    img[lit] = 0.5
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def main(argv=None):
    ap = argparse.ArgumentParser(description="Relative L2 error and brightness ratio of a hemirad EXR vs a reference")
    ap.add_argument("candidate", help="hemirad EXR (RGBA; A ignored)")
    ap.add_argument("reference", help="reference EXR from render_reference.py")
    ap.add_argument("mask", help="direct-light mask (EXR or .npy); > 0 = pixel sees an emitter")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--diff-png", metavar="OUT", help="write a false-colour relative difference PNG")
    ap.add_argument("--diff-range", type=float, default=0.1, help="saturation of --diff-png (default 0.1 = +-10%%)")
    ap.add_argument("--dilate", type=int, default=0, help="also exclude pixels within N pixels of a lit one")
    ap.add_argument("--by-surface", metavar="GLTF", help="also report per glTF node (pixels wholly on one node)")
    a = ap.parse_args(argv)

    c, r, m = read_rgb(a.candidate), read_rgb(a.reference), read_rgb(a.mask)
    if c.shape != r.shape:
        fail(2, f"image sizes differ: candidate {c.shape[1]}x{c.shape[0]}, reference {r.shape[1]}x{r.shape[0]}")
    if m.shape[:2] != r.shape[:2]:
        fail(2, f"image sizes differ: mask {m.shape[1]}x{m.shape[0]}, reference {r.shape[1]}x{r.shape[0]}")
    bad = int((~np.isfinite(c)).any(-1).sum())
    if bad:
        fail(3, f"candidate has {bad} pixels with non-finite values")
    if not np.isfinite(r).all():
        fail(2, "reference has non-finite values")

    lit = m.max(-1) > 0
    excl = dilate(lit, a.dilate) if a.dilate else lit
    res = {
        "candidate": a.candidate, "reference": a.reference, "mask": a.mask,
        "width": c.shape[1], "height": c.shape[0], "dilate": a.dilate,
        "all": stats(c, r, np.ones(lit.shape, bool)),
        "unlit": stats(c, r, ~excl),
    }
    side = os.path.splitext(a.reference)[0] + ".json"
    if os.path.exists(side):
        with open(side) as f:
            info = json.load(f)
        res["reference_info"] = {k: info.get(k) for k in ("spp", "variant", "render_seconds", "noise_rel_l2_full_spp",
                                                          "noise_rel_l2_full_spp_unlit")}
    if a.by_surface:
        ids, names = surface_ids(a.by_surface, c.shape[1], c.shape[0])
        res["by_surface"] = {}
        for i, n in enumerate(names):
            sel = (ids == i) & ~excl
            if sel.any():
                res["by_surface"][n] = stats(c, r, sel)
    if a.diff_png:
        import mitsuba as mi
        if mi.variant() is None:
            mi.set_variant("scalar_rgb")
        mi.Bitmap(false_colour(c, r, lit, a.diff_range)).write(a.diff_png)
        res["diff_png"] = a.diff_png

    if a.json:
        print(json.dumps(res, indent=1))
        return 0

    def line(label, s):
        if not s.get("pixels"):
            return f"{label:24s} (no pixels)"
        return (f"{label:24s} {s['pixels']:6d} px  rel_l2 {s['rel_l2']:.4f}  brightness {s['brightness_ratio']:.4f}"
                f"  (R {s['brightness_ratio_rgb'][0]:.4f} G {s['brightness_ratio_rgb'][1]:.4f}"
                f" B {s['brightness_ratio_rgb'][2]:.4f})")

    print(f"candidate {a.candidate} vs reference {a.reference} ({c.shape[1]}x{c.shape[0]})")
    print(line("(a) all pixels", res["all"]))
    print(line("(b) not seeing light" + (f" (dilate {a.dilate})" if a.dilate else ""), res["unlit"]))
    if "reference_info" in res:
        ri = res["reference_info"]
        fmt = lambda v: "n/a" if v is None else f"{v:.4f}"  # noqa: E731
        print(f"reference: {ri['spp']} spp ({ri['variant']}); its own noise rel_l2 ~ "
              f"{fmt(ri['noise_rel_l2_full_spp'])} (all), {fmt(ri['noise_rel_l2_full_spp_unlit'])} (unlit)")
    for n, s in res.get("by_surface", {}).items():
        print(line("  " + n, s))
    if a.diff_png:
        print(f"wrote {a.diff_png} (blue: candidate darker, red: brighter, saturating at +-{a.diff_range:.0%}; "
              f"grey: sees the light)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
