#!/usr/bin/env python3
"""Renders a path-traced reference of a glTF scene with Mitsuba 3, plus a direct-light mask.

Output (same conventions as hemirad's EXR, minus the alpha channel):
  OUT.exr        float32 RGB linear radiance (W m^-2 sr^-1), row 0 = top of the image, each pixel the
                 box-filtered footprint average (Mitsuba hdrfilm + box rfilter).
  MASK.exr       the same view with every BSDF reflectance 0 and max_depth 1: only emitters seen
                 directly by the camera contribute. mask > 0  <=>  the pixel "sees the light".
  OUT.json       spp, variant, wall time, noise estimate, command line.

The spp are rendered in passes of --pass-spp with different seeds (bounded memory, visible progress)
and averaged. Even and odd passes are also accumulated separately; the two half-spp images give
the reference's noise estimate (see README.md):
  noise(full) = ||A - B|| / (2 ||R||),   A, B = half-spp images, R = (A + B) / 2
(for independent halves Var(A - B) = 2 Var(half) = 4 Var(full)).

Example:
  /tmp/mtsvenv/bin/python tests/pathtrace/render_reference.py scenes/cornell.gltf \\
      --spp 16384 --out tests/pathtrace/reference/cornell_256.exr
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import gltf_to_mitsuba as g2m  # noqa: E402


def rel_l2(a, b, sel=None):
    d = (a - b).reshape(-1, a.shape[-1])
    r = b.reshape(-1, b.shape[-1])
    if sel is not None:
        d, r = d[sel.reshape(-1)], r[sel.reshape(-1)]
    return float(np.linalg.norm(d) / np.linalg.norm(r))


def write_exr(path, arr):
    import mitsuba as mi
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    mi.Bitmap(np.ascontiguousarray(arr, dtype=np.float32)).write(path)  # lossless PIZ, float32


def render_passes(scene, total_spp, pass_spp, seed0, label, time_limit=None, checkpoint=None):
    """Returns (sum_even, n_even, sum_odd, n_odd, seconds)."""
    import mitsuba as mi
    npass = max(1, (total_spp + pass_spp - 1) // pass_spp)
    acc = [None, None]
    cnt = [0, 0]
    t0 = time.perf_counter()
    for k in range(npass):
        img = np.array(mi.render(scene, spp=pass_spp, seed=seed0 + k), dtype=np.float64)
        h = k % 2
        acc[h] = img if acc[h] is None else acc[h] + img
        cnt[h] += 1
        el = time.perf_counter() - t0
        done = (k + 1) * pass_spp
        eta = el / (k + 1) * (npass - k - 1)
        print(f"[{label}] pass {k + 1}/{npass}: {done} spp, {el:.1f} s elapsed, "
              f"{done * scene_pixels(scene) / el / 1e6:.2f} Msamples/s, eta {eta:.0f} s", flush=True)
        if checkpoint and (k + 1) % checkpoint[0] == 0:
            checkpoint[1](sum(a for a in acc if a is not None) / (k + 1))
        if time_limit is not None and el * (k + 2) / (k + 1) > time_limit and k + 1 < npass:
            if cnt[0] == cnt[1]:  # stop on an even number of passes so the halves are equal
                print(f"[{label}] time limit {time_limit:.0f} s reached: stopping at {done} spp", flush=True)
                break
    if acc[1] is None:
        acc[1] = np.zeros_like(acc[0])
    return acc[0], cnt[0], acc[1], cnt[1], time.perf_counter() - t0


def scene_pixels(scene):
    s = scene.sensors()[0].film().size()
    return int(s[0]) * int(s[1])


def main(argv=None):
    ap = argparse.ArgumentParser(description="Mitsuba 3 path-traced reference + direct-light mask for a glTF scene")
    ap.add_argument("gltf", nargs="?", default=os.path.join(HERE, "..", "..", "scenes", "cornell.gltf"))
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16384, help="total samples per pixel (default 16384)")
    ap.add_argument("--pass-spp", type=int, default=256, help="spp per pass (default 256)")
    ap.add_argument("--mask-spp", type=int, default=1024, help="spp of the direct-light mask (default 1024)")
    ap.add_argument("--max-depth", type=int, default=-1,
                    help="path length limit; -1 = unbounded with Russian roulette (default)")
    ap.add_argument("--variant", default="llvm_ad_rgb",
                    help="Mitsuba variant (default llvm_ad_rgb: fastest on CPU here; scalar_rgb also works)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first pass (pass k uses seed+k)")
    ap.add_argument("--time-limit", type=float, default=None,
                    help="stop early (at an even number of passes) once this many seconds would be exceeded")
    ap.add_argument("--out", default=None, help="reference EXR (default tests/pathtrace/reference/<scene>_<W>.exr)")
    ap.add_argument("--mask", default=None, help="mask EXR or .npy (default: <out>_mask.exr)")
    ap.add_argument("--no-mask", action="store_true")
    ap.add_argument("--sky", type=float, default=None,
                    help="uniform sky radiance L (hemirad's --sky L): a constant emitter over the whole sphere")
    ap.add_argument("--checkpoint-every", type=int, default=8, help="rewrite OUT every N passes (0 = never)")
    a = ap.parse_args(argv)

    import mitsuba as mi
    mi.set_variant(a.variant)

    stem = os.path.splitext(os.path.basename(a.gltf))[0]
    out = a.out or os.path.join(HERE, "reference", f"{stem}_{a.width}.exr")
    mask_path = a.mask or os.path.splitext(out)[0] + "_mask.exr"

    g = g2m.load_gltf(a.gltf)
    wall0 = time.perf_counter()

    mask_secs = None
    mask = None
    if not a.no_mask:
        ms = mi.load_dict(g2m.scene_dict(scene=g, width=a.width, height=a.height, spp=a.mask_spp,
                                         max_depth=1, black=True, sky=a.sky))
        e, ne, o, no, mask_secs = render_passes(ms, a.mask_spp, min(a.pass_spp, a.mask_spp), 10_000_000 + a.seed,
                                                "mask")
        mask = ((e + o) / (ne + no)).astype(np.float32)
        if mask_path.endswith(".npy"):
            np.save(mask_path, mask)
        else:
            write_exr(mask_path, mask)
        print(f"mask: {int((mask.max(-1) > 0).sum())} of {a.width * a.height} pixels see an emitter; "
              f"wrote {mask_path} ({os.path.getsize(mask_path)} bytes)", flush=True)

    sc = mi.load_dict(g2m.scene_dict(scene=g, width=a.width, height=a.height, spp=a.pass_spp,
                                     max_depth=a.max_depth, sky=a.sky))
    ckpt = (a.checkpoint_every, lambda img: write_exr(out, img)) if a.checkpoint_every else None
    e, ne, o, no, secs = render_passes(sc, a.spp, a.pass_spp, a.seed, "ref", a.time_limit, ckpt)
    spp = (ne + no) * a.pass_spp
    ref = (e + o) / (ne + no)
    write_exr(out, ref)
    size = os.path.getsize(out)

    info = {
        "scene": os.path.relpath(os.path.abspath(a.gltf), os.path.join(HERE, "..", "..")),
        "width": a.width, "height": a.height, "spp": spp, "pass_spp": a.pass_spp, "passes": ne + no,
        "variant": a.variant, "integrator": f"path, max_depth={a.max_depth}" +
        (" (unbounded, Russian roulette from depth 5)" if a.max_depth < 0 else ""),
        "render_seconds": round(secs, 1), "mask_seconds": round(mask_secs, 1) if mask_secs else None,
        "mask_spp": None if a.no_mask else a.mask_spp,
        "sky": a.sky,
        "wall_seconds": round(time.perf_counter() - wall0, 1),
        "exr_bytes": size,
        "command": " ".join(sys.argv),
    }
    if no > 0 and ne == no:
        A, B = e / ne, o / no
        info["noise_rel_l2_half_spp"] = rel_l2(A, B) / np.sqrt(2)
        info["noise_rel_l2_full_spp"] = rel_l2(A, B) / 2
        if mask is not None:
            dark = mask.max(-1) == 0
            d = (A - B)[dark]
            info["noise_rel_l2_full_spp_unlit"] = float(np.linalg.norm(d) / np.linalg.norm(ref[dark]) / 2)
    elif no > 0:
        print("halves unequal: noise estimate skipped")
    print(json.dumps(info, indent=1))
    with open(os.path.splitext(out)[0] + ".json", "w") as f:
        json.dump(info, f, indent=1)
        f.write("\n")
    print(f"reference: {spp} spp, variant {a.variant}, {secs:.1f} s render "
          f"({info['wall_seconds']:.1f} s wall incl. mask), wrote {out} ({size} bytes)")


if __name__ == "__main__":
    sys.exit(main())
