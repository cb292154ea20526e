//! Polygon clipping and triangle scan conversion shared by the hemicube item buffer and the camera.
//!
//! Clip space: a vertex is `(x, y, w, d)` where the visible volume is `|x| ≤ w`, `|y| ≤ w` (each
//! caller adds its own planes) and `d` is the distance along the view axis that the near plane
//! limits. Projection divides by `w`; the depth key that is interpolated is affine in screen space
//! (`1/w` for perspective views).
//!
//! Scan conversion snaps vertices to a fixed-point grid of 1/256 pixel and evaluates integer edge
//! functions at pixel centres, with a top-left style tie rule: a pixel centre exactly on an edge
//! belongs to exactly one of the two triangles sharing that edge. A watertight mesh therefore covers
//! every pixel once — no gaps, no double counting — which is what makes hemicube rows sum to 1 in
//! closed scenes. Clipping computes each edge/plane intersection from the edge's endpoints in a
//! canonical order, so neighbours that share a clipped edge get bit-identical vertices.

/// Fixed-point subpixel precision: 8 bits.
const SUBPIXEL: f32 = 256.0;
const HALF: i64 = 128;
const ONE: i64 = 256;

/// A vertex before the perspective divide, with its barycentric position in the source triangle.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ClipVertex {
    /// `(x, y, w, d)`.
    pub p: [f32; 4],
    /// Barycentric coordinates in the original triangle (for attribute interpolation).
    pub bary: [f32; 3],
}

/// A half-space `c · p + k ≥ 0` in clip space.
#[derive(Clone, Copy, Debug)]
pub struct Plane {
    pub c: [f32; 4],
    pub k: f32,
}

impl Plane {
    fn distance(&self, p: &[f32; 4]) -> f32 {
        self.c[0] * p[0] + self.c[1] * p[1] + self.c[2] * p[2] + self.c[3] * p[3] + self.k
    }
}

/// Most vertices a triangle can have after clipping by up to six planes.
pub const MAX_CLIPPED: usize = 9;

/// A convex polygon from clipping, stored inline (no allocation per triangle).
#[derive(Clone, Copy, Debug)]
pub struct Polygon {
    pub v: [ClipVertex; MAX_CLIPPED],
    pub len: usize,
}

impl Polygon {
    pub fn triangle(t: [ClipVertex; 3]) -> Self {
        let mut v = [ClipVertex::default(); MAX_CLIPPED];
        v[..3].copy_from_slice(&t);
        Polygon { v, len: 3 }
    }
}

/// Where every vertex is with respect to a plane set.
pub enum Classify {
    /// All vertices inside every plane: no clipping needed.
    Inside,
    /// All vertices outside one plane: nothing visible.
    Outside,
    /// Needs clipping against the planes whose bits are set (plane `k` is bit `k`); the others hold
    /// every vertex, so clipping by them would change nothing.
    Straddles(u8),
}

/// Classifies a triangle against planes (at most 8).
pub fn classify(t: &[ClipVertex; 3], planes: &[Plane]) -> Classify {
    let mut straddled = 0u8;
    for (k, pl) in planes.iter().enumerate() {
        let d = [pl.distance(&t[0].p), pl.distance(&t[1].p), pl.distance(&t[2].p)];
        if d[0] < 0.0 && d[1] < 0.0 && d[2] < 0.0 {
            return Classify::Outside;
        }
        if d[0] < 0.0 || d[1] < 0.0 || d[2] < 0.0 {
            straddled |= 1 << k;
        }
    }
    if straddled == 0 {
        Classify::Inside
    } else {
        Classify::Straddles(straddled)
    }
}

fn lex_less(a: &[f32; 4], b: &[f32; 4]) -> bool {
    for i in 0..4 {
        match a[i].total_cmp(&b[i]) {
            std::cmp::Ordering::Less => return true,
            std::cmp::Ordering::Greater => return false,
            std::cmp::Ordering::Equal => {}
        }
    }
    false
}

/// The point where edge `a`–`b` crosses the plane, computed from the lexicographically smaller
/// endpoint so that both triangles sharing the edge get the same bits.
fn intersect(a: &ClipVertex, da: f32, b: &ClipVertex, db: f32) -> ClipVertex {
    let (s, ds, e, de) = if lex_less(&a.p, &b.p) { (a, da, b, db) } else { (b, db, a, da) };
    let t = ds / (ds - de);
    let mut out = ClipVertex::default();
    for i in 0..4 {
        out.p[i] = s.p[i] + (e.p[i] - s.p[i]) * t;
    }
    for i in 0..3 {
        out.bary[i] = s.bary[i] + (e.bary[i] - s.bary[i]) * t;
    }
    out
}

/// Clips `src` by one plane into `dst` (Sutherland–Hodgman step).
fn clip_one(src: &Polygon, dst: &mut Polygon, pl: &Plane) {
    let mut d = [0.0f32; MAX_CLIPPED];
    for (di, v) in d.iter_mut().zip(&src.v[..src.len]) {
        *di = pl.distance(&v.p);
    }
    let mut n = 0;
    for i in 0..src.len {
        let j = if i + 1 == src.len { 0 } else { i + 1 };
        let (vi, vj) = (&src.v[i], &src.v[j]);
        // A vertex on the plane is inside and is the crossing itself: an edge gets a crossing only
        // where its ends are strictly on opposite sides, so no vertex is emitted twice.
        if d[i] >= 0.0 {
            if n < MAX_CLIPPED {
                dst.v[n] = *vi;
                n += 1;
            }
            if d[i] > 0.0 && d[j] < 0.0 && n < MAX_CLIPPED {
                dst.v[n] = intersect(vi, d[i], vj, d[j]);
                n += 1;
            }
        } else if d[j] > 0.0 && n < MAX_CLIPPED {
            dst.v[n] = intersect(vi, d[i], vj, d[j]);
            n += 1;
        }
    }
    dst.len = n;
}

/// Sutherland–Hodgman clipping of a convex polygon by the planes selected in `mask` (bit `k` for
/// `planes[k]`), in plane order.
pub fn clip(poly: &mut Polygon, planes: &[Plane], mask: u8) {
    let mut tmp = Polygon { v: [ClipVertex::default(); MAX_CLIPPED], len: 0 };
    let mut in_tmp = false;
    for (k, pl) in planes.iter().enumerate() {
        if mask & (1 << k) == 0 {
            continue;
        }
        if in_tmp {
            clip_one(&tmp, poly, pl);
        } else {
            clip_one(poly, &mut tmp, pl);
        }
        in_tmp = !in_tmp;
        if (if in_tmp { tmp.len } else { poly.len }) == 0 {
            break;
        }
    }
    if in_tmp {
        *poly = tmp;
    }
}

/// Maps `x/w`, `y/w` to pixels: `px = sx·x/w + cx`, `py = sy·y/w + cy`.
#[derive(Clone, Copy, Debug)]
pub struct Viewport {
    pub sx: f32,
    pub cx: f32,
    pub sy: f32,
    pub cy: f32,
    pub width: usize,
    pub height: usize,
    /// Depth key: `1/w` (perspective) when true, `−d` (orthographic, `w = 1`) when false.
    pub perspective: bool,
}

/// A projected vertex: pixel position, depth key (larger is nearer), `1/w` for perspective-correct
/// interpolation, and its barycentric position in the source triangle.
#[derive(Clone, Copy, Debug, Default)]
pub struct ScreenVertex {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub inv_w: f32,
    pub bary: [f32; 3],
}

impl Viewport {
    pub fn project(&self, v: &ClipVertex) -> ScreenVertex {
        let inv_w = 1.0 / v.p[2];
        ScreenVertex {
            x: self.sx * v.p[0] * inv_w + self.cx,
            y: self.sy * v.p[1] * inv_w + self.cy,
            z: if self.perspective { inv_w } else { -v.p[3] },
            inv_w,
            bary: v.bary,
        }
    }
}

/// Calls `f` on each fan triangle of a clipped polygon after projection.
#[inline]
pub fn for_each_triangle(poly: &Polygon, vp: &Viewport, mut f: impl FnMut(&[ScreenVertex; 3])) {
    if poly.len < 3 {
        return;
    }
    let first = vp.project(&poly.v[0]);
    let mut prev = vp.project(&poly.v[1]);
    for i in 2..poly.len {
        let cur = vp.project(&poly.v[i]);
        f(&[first, prev, cur]);
        prev = cur;
    }
}

/// A covered pixel: its coordinates, the interpolated depth key, and the screen-space barycentric
/// weights of the three vertices (for perspective-correct shading use them with `inv_w`).
#[derive(Clone, Copy, Debug)]
pub struct Fragment {
    pub x: usize,
    pub y: usize,
    pub z: f32,
    pub lambda: [f32; 3],
}

/// A vertex snapped to the fixed-point grid: position in 1/256 pixel, and the depth key.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FixedVertex {
    pub x: i64,
    pub y: i64,
    pub z: f32,
}

/// Snaps a pixel coordinate to 1/256 pixel: floor(256 x + ½), without a libm call (no SSE4.1 round
/// instruction in the baseline target).
#[inline(always)]
pub fn snap(v: f32) -> i64 {
    let r = v * SUBPIXEL + 0.5;
    let i = r as i64;
    // Saturating: `as` already saturates far out (and maps NaN to 0), where `i − 1` would overflow.
    i.saturating_sub(i64::from((i as f32) > r))
}

/// Largest snapped coordinate [`fill_fixed`] rasterises, in 1/256 pixel (2²¹ pixels): the edge
/// functions multiply two coordinate differences, which must stay within i64.
pub const MAX_FIXED: i64 = 1 << 29;

impl ScreenVertex {
    #[inline(always)]
    pub fn snapped(&self) -> FixedVertex {
        FixedVertex { x: snap(self.x), y: snap(self.y), z: self.z }
    }
}

/// Scan-converts one triangle over pixel rows `rows` (a band of the viewport), calling `f` for every
/// pixel whose centre it covers under the tie rule. The vertex order `f` sees in `lambda` is the
/// order given.
#[inline(always)]
pub fn fill(t: &[ScreenVertex; 3], width: usize, rows: std::ops::Range<usize>, f: impl FnMut(Fragment)) {
    fill_fixed(&[t[0].snapped(), t[1].snapped(), t[2].snapped()], width, rows, f);
}

/// [`fill`] for vertices already snapped (so a vertex shared by many triangles is snapped once).
#[inline(always)]
pub fn fill_fixed(t: &[FixedVertex; 3], width: usize, rows: std::ops::Range<usize>, mut f: impl FnMut(Fragment)) {
    let px = [t[0].x, t[1].x, t[2].x];
    let py = [t[0].y, t[1].y, t[2].y];
    // A clipped polygon lies within its viewport; vertices millions of pixels out come only from
    // rounding in the clipper on extreme geometry, and their products would overflow.
    if px.iter().chain(&py).any(|c| !(-MAX_FIXED..=MAX_FIXED).contains(c)) {
        return;
    }
    let mut area = (px[1] - px[0]) * (py[2] - py[0]) - (py[1] - py[0]) * (px[2] - px[0]);
    if area == 0 {
        return;
    }
    // Orient positively; remember the permutation so `lambda` follows the caller's vertex order.
    let order = if area > 0 { [0, 1, 2] } else { [0, 2, 1] };
    area = area.abs();
    let x = order.map(|i| px[i]);
    let y = order.map(|i| py[i]);
    let zs = order.map(|i| t[i].z);

    let min_x = x[0].min(x[1]).min(x[2]);
    let max_x = x[0].max(x[1]).max(x[2]);
    let min_y = y[0].min(y[1]).min(y[2]);
    let max_y = y[0].max(y[1]).max(y[2]);
    // Pixel i has its centre at i·256 + 128.
    let first = |m: i64| (m - HALF).div_euclid(ONE) + i64::from((m - HALF).rem_euclid(ONE) != 0);
    let last = |m: i64| (m - HALF).div_euclid(ONE);
    let x0 = first(min_x).max(0);
    let x1 = last(max_x).min(width as i64 - 1);
    let y0 = first(min_y).max(rows.start as i64);
    let y1 = last(max_y).min(rows.end as i64 - 1);
    if x0 > x1 || y0 > y1 {
        return;
    }

    // Edge k runs from vertex k to vertex k+1; E_k > 0 inside. E_k is the weight of the vertex
    // opposite, k+2.
    let edge = |k: usize| {
        let (a, b) = (k, (k + 1) % 3);
        let dx = x[b] - x[a];
        let dy = y[b] - y[a];
        // Tie rule: an edge owns the centres on it when it runs "down" (dy < 0) or exactly
        // horizontally to the right; the same edge traversed by the neighbour the other way does not.
        let bias = if dy < 0 || (dy == 0 && dx > 0) { 0 } else { -1 };
        (dx, dy, x[a], y[a], bias)
    };
    let e = [edge(0), edge(1), edge(2)];
    let sx = x0 * ONE + HALF;
    let sy = y0 * ONE + HALF;
    let eval = |k: usize| {
        let (dx, dy, ax, ay, bias) = e[k];
        dx * (sy - ay) - dy * (sx - ax) + bias
    };
    let mut row = [eval(0), eval(1), eval(2)];
    let step_x = [-e[0].1 * ONE, -e[1].1 * ONE, -e[2].1 * ONE];
    let step_y = [e[0].0 * ONE, e[1].0 * ONE, e[2].0 * ONE];

    // Depth plane z = z0 + λ1 (z1 − z0) + λ2 (z2 − z0), stepped incrementally in f32; λ from the
    // (unbiased) edge values for callers that interpolate attributes.
    let inv_area = 1.0 / area as f32;
    let (dz1, dz2) = (zs[1] - zs[0], zs[2] - zs[0]);
    let z_at = |w2: i64, w0: i64| zs[0] + (w2 as f32 * inv_area) * dz1 + (w0 as f32 * inv_area) * dz2;
    // λ1 is E_2 / area and λ2 is E_0 / area, so z's screen gradient follows from the edge steps.
    let dz_dx = (step_x[2] as f32 * dz1 + step_x[0] as f32 * dz2) * inv_area;
    let dz_dy = (step_y[2] as f32 * dz1 + step_y[0] as f32 * dz2) * inv_area;
    let bias = [e[0].4, e[1].4, e[2].4];
    let mut inverse = [0usize; 3];
    for (pos, &orig) in order.iter().enumerate() {
        inverse[orig] = pos;
    }
    let mut z_row = z_at(row[2] - bias[2], row[0] - bias[0]);
    // Exclusive ranges: `..=` iterates measurably slower in this loop.
    for yy in y0..y1 + 1 {
        let mut w = row;
        let mut z = z_row;
        let mut entered = false;
        for xx in x0..x1 + 1 {
            if (w[0] | w[1] | w[2]) >= 0 {
                entered = true;
                // Unbias for interpolation (the bias only decides ownership).
                let l2 = (w[0] - bias[0]) as f32 * inv_area; // weight of vertex 2 (opposite edge 0)
                let l0 = (w[1] - bias[1]) as f32 * inv_area; // weight of vertex 0
                let l1 = (w[2] - bias[2]) as f32 * inv_area; // weight of vertex 1
                let lam = [l0, l1, l2];
                f(Fragment {
                    x: xx as usize,
                    y: yy as usize,
                    z,
                    lambda: [lam[inverse[0]], lam[inverse[1]], lam[inverse[2]]],
                });
            } else if entered {
                // A triangle's row is one run of pixels: past its end there is nothing more.
                break;
            }
            z += dz_dx;
            w[0] += step_x[0];
            w[1] += step_x[1];
            w[2] += step_x[2];
        }
        z_row += dz_dy;
        row[0] += step_y[0];
        row[1] += step_y[1];
        row[2] += step_y[2];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sv(x: f32, y: f32) -> ScreenVertex {
        ScreenVertex { x, y, z: 1.0, inv_w: 1.0, bary: [0.0; 3] }
    }

    fn coverage(tris: &[[ScreenVertex; 3]], w: usize, h: usize) -> Vec<u32> {
        let mut c = vec![0u32; w * h];
        for t in tris {
            fill(t, w, 0..h, |fr| c[fr.y * w + fr.x] += 1);
        }
        c
    }

    #[test]
    fn a_quad_split_on_pixel_centres_covers_each_pixel_once() {
        // Vertices on pixel centres put many centres exactly on edges.
        let (a, b, c, d) = (sv(0.5, 0.5), sv(7.5, 0.5), sv(7.5, 7.5), sv(0.5, 7.5));
        let cov = coverage(&[[a, b, c], [a, c, d]], 8, 8);
        assert!(cov.iter().all(|&n| n <= 1));
        // Covered: the closed square [0.5, 7.5]² owns centres on two of its four sides.
        assert_eq!(cov.iter().filter(|&&n| n == 1).count(), 49);
    }

    #[test]
    fn winding_does_not_matter_and_lambda_follows_input_order() {
        let t = [sv(0.0, 0.0), sv(8.0, 0.0), sv(0.0, 8.0)];
        let r = [t[0], t[2], t[1]];
        assert_eq!(coverage(&[t], 8, 8), coverage(&[r], 8, 8));
        fill(&r, 8, 0..8, |fr| {
            let s: f32 = fr.lambda.iter().sum();
            assert!((s - 1.0).abs() < 1e-5);
            // r[1] is the vertex at (0, 8): its weight grows with y.
            assert!((fr.lambda[1] - (fr.y as f32 + 0.5) / 8.0).abs() < 1e-4);
        });
    }

    /// Each fragment's weights are the barycentric coordinates of its pixel centre (of the
    /// snapped vertices) and its depth is the depth plane there, to f32 rounding: the tie rule's
    /// bias decides ownership only. Small triangles, where one unit of an edge function is a
    /// visible share of a weight, in every vertex order.
    #[test]
    fn fragments_carry_the_exact_weights_and_depth_of_their_pixel_centre() {
        let shapes = [[(0.3, 0.2), (2.1, 0.6), (0.9, 1.9)], [(4.05, 3.9), (5.6, 4.3), (4.2, 5.45)]];
        let depths = [0.1f32, 0.9, 0.4];
        let mut fragments = 0;
        for shape in shapes {
            for rot in 0..6 {
                let idx = [[0, 1, 2], [1, 2, 0], [2, 0, 1], [0, 2, 1], [2, 1, 0], [1, 0, 2]][rot];
                let t = idx.map(|i| ScreenVertex { z: depths[i], ..sv(shape[i].0, shape[i].1) });
                let q = t.map(|v| v.snapped());
                let (x, y) = (q.map(|v| v.x as f64 / ONE as f64), q.map(|v| v.y as f64 / ONE as f64));
                let det = (x[1] - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (y[1] - y[0]);
                fill(&t, 8, 0..8, |fr| {
                    fragments += 1;
                    let (px, py) = (fr.x as f64 + 0.5, fr.y as f64 + 0.5);
                    let l1 = ((px - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (py - y[0])) / det;
                    let l2 = ((x[1] - x[0]) * (py - y[0]) - (px - x[0]) * (y[1] - y[0])) / det;
                    let want = [1.0 - l1 - l2, l1, l2];
                    let z: f64 = (0..3).map(|k| want[k] * t[k].z as f64).sum();
                    for k in 0..3 {
                        assert!(
                            (fr.lambda[k] as f64 - want[k]).abs() < 1e-6,
                            "{rot}: λ {:?} against {want:?}",
                            fr.lambda
                        );
                    }
                    assert!((fr.z as f64 - z).abs() < 1e-6, "{rot} at ({px}, {py}): z {} against {z}", fr.z);
                });
            }
        }
        assert!(fragments >= 12, "{fragments} fragments");
    }

    /// Two points on one pixel, 1 and 3 m away: both land on the pixel `sx·x/w + cx`,
    /// `sy·y/w + cy`, and the nearer has the larger depth key, `1/w` in perspective and `−d`
    /// orthographic (`w = 1`), so the z-buffer keeps it in either projection.
    #[test]
    fn the_nearer_point_has_the_larger_depth_key_in_both_projections() {
        for perspective in [true, false] {
            let vp = Viewport { sx: 4.0, cx: 4.0, sy: -2.0, cy: 3.0, width: 8, height: 8, perspective };
            let at = |d: f32| {
                let w = if perspective { d } else { 1.0 };
                vp.project(&ClipVertex { p: [0.5 * w, 0.25 * w, w, d], bary: [1.0, 0.0, 0.0] })
            };
            let (near, far) = (at(1.0), at(3.0));
            for v in [near, far] {
                assert!((v.x - 6.0).abs() < 1e-6 && (v.y - 2.5).abs() < 1e-6, "({}, {})", v.x, v.y);
                assert_eq!(v.bary, [1.0, 0.0, 0.0]);
            }
            let keys = if perspective { (1.0, 1.0 / 3.0) } else { (-1.0, -3.0) };
            assert!(
                (near.z - keys.0).abs() < 1e-6 && (far.z - keys.1).abs() < 1e-6,
                "{perspective}: {} {}",
                near.z,
                far.z
            );
            let far_inv_w = if perspective { 1.0 / 3.0 } else { 1.0 };
            assert!((near.inv_w - 1.0).abs() < 1e-6 && (far.inv_w - far_inv_w).abs() < 1e-6);
        }
    }

    /// Outside means every vertex strictly outside one plane; a vertex on a plane is held by it.
    #[test]
    fn classify_names_the_planes_a_triangle_crosses() {
        // 0 ≤ x, 0 ≤ y, x ≤ 1 (bits 0, 1, 2).
        let planes = [
            Plane { c: [1.0, 0.0, 0.0, 0.0], k: 0.0 },
            Plane { c: [0.0, 1.0, 0.0, 0.0], k: 0.0 },
            Plane { c: [-1.0, 0.0, 0.0, 0.0], k: 1.0 },
        ];
        let at = |v: [[f32; 2]; 3]| v.map(|[x, y]| ClipVertex { p: [x, y, 1.0, 1.0], bary: [0.0; 3] });
        let class = |v| match classify(&at(v), &planes) {
            Classify::Inside => "inside".to_string(),
            Classify::Outside => "outside".to_string(),
            Classify::Straddles(mask) => format!("straddles {mask:03b}"),
        };
        let cases = [
            ([[0.2, 0.2], [0.8, 0.2], [0.5, 0.9]], "inside"),
            ([[0.0, 0.0], [1.0, 0.0], [0.5, 0.9]], "inside"),
            ([[0.2, 0.2], [0.8, 0.2], [0.5, 0.0]], "inside"),
            ([[-0.5, 0.2], [-0.1, 0.2], [-0.3, 0.9]], "outside"),
            ([[0.2, -0.5], [-0.1, 0.2], [0.3, 0.9]], "straddles 011"),
            ([[-0.5, 0.2], [1.5, 0.2], [0.5, 0.9]], "straddles 101"),
            ([[0.0, 0.2], [-0.1, 0.2], [-0.3, 0.9]], "straddles 001"),
            ([[-0.5, 0.2], [0.0, 0.4], [-0.3, 0.9]], "straddles 001"),
            ([[-0.5, 0.2], [-0.1, 0.2], [0.0, 0.9]], "straddles 001"),
            ([[0.5, -0.2], [1.2, 0.3], [2.0, 0.9]], "straddles 110"),
            ([[1.5, 0.2], [1.1, 0.2], [1.3, 0.9]], "outside"),
        ];
        for (v, want) in cases {
            assert_eq!(class(v), want, "{v:?}");
        }
    }

    #[test]
    fn clipping_shared_edges_gives_identical_vertices() {
        let a = ClipVertex { p: [-3.0, 0.2, 1.0, 1.0], bary: [1.0, 0.0, 0.0] };
        let b = ClipVertex { p: [2.0, 0.7, 1.5, 1.5], bary: [0.0, 1.0, 0.0] };
        let planes = [Plane { c: [1.0, 0.0, 1.0, 0.0], k: 0.0 }];
        let x1 = intersect(&a, planes[0].distance(&a.p), &b, planes[0].distance(&b.p));
        let x2 = intersect(&b, planes[0].distance(&b.p), &a, planes[0].distance(&a.p));
        assert_eq!(x1.p, x2.p);
        let mut poly = Polygon::triangle([a, b, ClipVertex { p: [0.0, 3.0, 2.0, 2.0], bary: [0.0, 0.0, 1.0] }]);
        clip(&mut poly, &planes, 1);
        assert_eq!(poly.len, 4);
        assert!(poly.v[..poly.len].iter().all(|v| planes[0].distance(&v.p) >= -1e-6));
    }

    /// A vertex on the plane is kept, once, whichever side its neighbours are on; the part beyond
    /// the plane is cut at the plane. (A duplicate would only add a zero-area fan triangle, but it
    /// takes a slot of the nine a clipped polygon has.)
    #[test]
    fn clipping_keeps_a_vertex_on_the_plane_once() {
        let plane = [Plane { c: [1.0, 0.0, 0.0, 0.0], k: 0.0 }];
        let v = |x: f32, y: f32, i: usize| {
            let mut bary = [0.0; 3];
            bary[i] = 1.0;
            ClipVertex { p: [x, y, 1.0, 1.0], bary }
        };
        for (tri, want) in [
            ([v(0.0, 0.0, 0), v(1.0, 0.0, 1), v(0.5, 1.0, 2)], vec![[0.0, 0.0], [1.0, 0.0], [0.5, 1.0]]),
            ([v(1.0, 0.0, 0), v(0.0, 0.5, 1), v(1.0, 1.0, 2)], vec![[1.0, 0.0], [0.0, 0.5], [1.0, 1.0]]),
            ([v(0.0, 0.0, 0), v(1.0, 0.0, 1), v(-1.0, 1.0, 2)], vec![[0.0, 0.0], [1.0, 0.0], [0.0, 0.5]]),
            ([v(0.0, 0.0, 0), v(-1.0, 1.0, 1), v(1.0, 0.0, 2)], vec![[0.0, 0.0], [0.0, 0.5], [1.0, 0.0]]),
            ([v(0.0, 0.0, 0), v(-1.0, 0.0, 1), v(-1.0, 1.0, 2)], vec![[0.0, 0.0]]),
        ] {
            let mut poly = Polygon::triangle(tri);
            clip(&mut poly, &plane, 1);
            let got: Vec<[f32; 2]> = poly.v[..poly.len].iter().map(|c| [c.p[0], c.p[1]]).collect();
            assert_eq!(got, want);
        }
    }

    proptest! {
        /// Any fan of triangles around a common vertex, tiling a convex polygon, covers each pixel at
        /// most once, and every pixel centre strictly inside the polygon exactly once.
        #[test]
        fn fans_tile_without_gaps_or_overlaps(
            cx in 2.0f32..14.0, cy in 2.0f32..14.0,
            radius in 3.0f32..9.0, n in 3usize..12, phase in 0.0f32..std::f32::consts::TAU,
        ) {
            let centre = sv(cx, cy);
            let ring: Vec<ScreenVertex> = (0..n)
                .map(|i| {
                    let a = phase + i as f32 * std::f32::consts::TAU / n as f32;
                    sv(cx + radius * a.cos(), cy + radius * a.sin())
                })
                .collect();
            let tris: Vec<[ScreenVertex; 3]> = (0..n).map(|i| [centre, ring[i], ring[(i + 1) % n]]).collect();
            let cov = coverage(&tris, 16, 16);
            prop_assert!(cov.iter().all(|&c| c <= 1));
            // Centres well inside the inscribed circle must be covered.
            let inner = radius * (std::f32::consts::PI / n as f32).cos() - 0.01;
            for y in 0..16 {
                for x in 0..16 {
                    let (px, py) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
                    if (px * px + py * py).sqrt() < inner {
                        prop_assert_eq!(cov[y * 16 + x], 1, "pixel {},{}", x, y);
                    }
                }
            }
        }
    }
}
