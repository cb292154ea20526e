//! An independent reference solver: the answer the progressive solver's element error is measured
//! against (`hemirad bench`, `tests/it/reference.rs`).
//!
//! It solves the constant-element (Galerkin) radiosity system on the progressive solver's elements,
//!
//! `B_i = E_i + ρ_i (H_i + Σ_j F_ij B_j)`, with
//! `F_ij = (1/A_i) ∫_{A_i} ∫_{A_j} cos θ_x cos θ_y V(x, y) / (π r²) dA_y dA_x`,
//!
//! where `B` is radiosity (W/m², per RGB channel), `E = π L_e` the emitted radiosity of a surface of
//! emitted radiance `L_e` (W·m⁻²·sr⁻¹), `ρ` the diffuse reflectance, `H_i` the mean irradiance of
//! element `i` from point lights (W/m²), `F_ij` the dimensionless form factor (the fraction of the
//! light leaving `i` that reaches `j`), `A` areas (m²), `r = |y − x|` (m) and `V ∈ {0, 1}` whether
//! the segment between the two points is clear. Reciprocity, `A_i F_ij = A_j F_ji` (Cohen & Wallace
//! 1993, §2.5), lets each unordered pair be integrated once, as `G_ij = A_i F_ij` (m²).
//!
//! It shares with the solver it judges only the elements' triangles and the scene, so that a mistake
//! in the solver's kernels, visibility, burial flags, emission or bookkeeping shows up as a
//! difference:
//!
//! * **Kernel**: Gauss quadrature, no contour integral. The point factor `∫_{A_j} cos θ_x cos θ_y /
//!   (π r²) dA_y` is integrated over the source triangle `j` with Radon's 7-point degree-5 rule,
//!   its difference from Dunavant's 6-point degree-4 rule the error estimate, adaptively (the part
//!   with the largest estimate split in four, until the estimates sum to the tolerance); the outer
//!   integral over `i` the same way. Well-separated pairs, most of them, are settled by the product
//!   rules at once. Each pair to [`Settings::kernel_tolerance`]; Howell's plates and a closed cube
//!   (unit tests) come out within a few 1e-6.
//! * **Visibility**: rays between the 3-point rule's points of both elements, kernel-weighted;
//!   where they disagree (a penumbra) or an occluder touches either element (a contact, where a
//!   shadow starts), both are split in four and the rays repeated, to
//!   [`Settings::visibility_depth`].
//!   Rays are tested against the scene's input triangles (Möller & Trumbore 1997, f64), every
//!   one that could block the pair (in front of both elements, with the pair's points on both
//!   sides of its plane and its box meeting theirs): no acceleration structure, and the input
//!   rather than the mesh, so it is independent of meshing's contact cutting and burial flags. An
//!   element under a block comes out dark because its rays hit the block.
//! * **Sources**: emission `E = π L_e` and reflectance come from the scene's materials (the mesh's
//!   per-element texture means where a material has a texture); point and spot lights are
//!   integrated over each element like a point factor (inverse-square law × cosine × falloff),
//!   with rays to the light.
//! * **Solution**: Gauss–Seidel on the full system (lower and upper parts from the one stored copy
//!   of each pair) until no element's radiosity changes in a sweep by more than
//!   [`SWEEP_TOLERANCE`] of the largest. A sweep contracts the error by at most
//!   `ρ_max · max_i Σ_j F_ij ≤ ρ_max`, so what is left is below `SWEEP_TOLERANCE · ρ_max / (1 − ρ_max)`
//!   of the largest radiosity.
//!
//! Its own error on the Cornell box, against itself with a finer kernel and a deeper visibility
//! refinement, is the unit test `the_reference_solver_converges`; the progressive solver's error
//! against it, an order larger, is `tests/it/reference.rs`.
//!
//! Cost is O(N²) pairs × the input triangles that may block each, and the pairs are kept (8 bytes
//! each), so it is meant for meshes of up to a few tens of thousands of elements in scenes of a few
//! hundred input triangles.

use crate::color::Rgb;
use crate::mesh::{Mesh, Side};
use crate::scene::{PointLight, Scene};
use glam::DVec3;
use rayon::prelude::*;
use std::f64::consts::PI;
use std::time::Instant;

/// How closely to integrate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Settings {
    /// A pair's kernel integral is accepted when its error estimates sum to this fraction of
    /// `A_i A_j / (π d²)` (`d` the centroid distance), the unprojected size of the pair's `G_ij`: an
    /// error in `F_ij` below `kernel_tolerance · A_j / (π d²)`, which summed over a row of a room
    /// is a few times the tolerance. The estimates are those of the lower-degree rule; the value
    /// kept is the degree-5 one, far closer.
    pub kernel_tolerance: f64,
    /// Deepest visibility subdivision: where the 9 rays of a pair disagree (or an occluder touches
    /// it), both triangles are split and each of the 16 sub-pairs casts its own 9, and so on down
    /// to this many levels (9 · 16^depth rays at most per pair).
    pub visibility_depth: u32,
}

/// Default [`Settings::kernel_tolerance`].
pub const KERNEL_TOLERANCE: f64 = 1e-4;

/// Default [`Settings::visibility_depth`]: a penumbra pair is sampled by 153 rays, stratified over
/// both elements. What a deeper level and a finer kernel change on the Cornell box is the test
/// `the_reference_solver_converges` below.
pub const VISIBILITY_DEPTH: u32 = 1;

impl Default for Settings {
    fn default() -> Self {
        Settings { kernel_tolerance: KERNEL_TOLERANCE, visibility_depth: VISIBILITY_DEPTH }
    }
}

/// Most splits of one adaptive quadrature (each makes four parts of one). Only integrals near a
/// singularity come close: pairs of elements sharing an edge or a corner, and points near such an
/// edge.
pub const MAX_SPLITS: usize = 64;

/// Parts of a quadrature at least this many radii (summed) from each other, or from a point
/// where the integrand peaks, are far enough apart for the rules' error estimate to be trusted.
pub const SEPARATION: f64 = 2.0;

/// Gauss–Seidel stops when the largest change of a sweep is below this fraction of the largest
/// radiosity.
pub const SWEEP_TOLERANCE: f64 = 1e-7;

/// Sweeps are capped here; a system with ρ < 1 converges long before (the Cornell box: about 20).
const MAX_SWEEPS: usize = 10_000;

/// Ray endpoints are lifted off their elements along the normal by this fraction of the scene's
/// size, so a ray does not hit the triangle it starts or ends on; far below any element size.
const LIFT: f64 = 1e-7;

/// Points within this many lifts of an occluder count as touching it ([`Occluder::touches`]):
/// contact vertices lie on the input triangles to rounding, far below it.
const CONTACT: f64 = 10.0;

/// A ray closer than this (radians) to an occluder's plane is taken to pass it: it cannot cross
/// a triangle it runs along.
const PARALLEL: f64 = 1e-12;

/// A quadrature rule on a triangle: barycentric coordinates and weights (summing to 1).
type Rule = [([f64; 3], f64)];

/// Radon's 7-point rule, exact for polynomials of degree 5 on a triangle: barycentric coordinates
/// and weights (summing to 1).
const RULE7: [([f64; 3], f64); 7] = {
    const A1: f64 = 0.101_286_507_323_456_34; // (6 − √15)/21
    const B1: f64 = 0.797_426_985_353_087_3; // (9 + 2√15)/21
    const W1: f64 = 0.125_939_180_544_827_15; // (155 − √15)/1200
    const A2: f64 = 0.470_142_064_105_115_1; // (6 + √15)/21
    const B2: f64 = 0.059_715_871_789_769_82; // (9 − 2√15)/21
    const W2: f64 = 0.132_394_152_788_506_2; // (155 + √15)/1200
    const C: f64 = 1.0 / 3.0;
    [
        ([C, C, C], 0.225),
        ([B1, A1, A1], W1),
        ([A1, B1, A1], W1),
        ([A1, A1, B1], W1),
        ([B2, A2, A2], W2),
        ([A2, B2, A2], W2),
        ([A2, A2, B2], W2),
    ]
};

/// Dunavant's 6-point rule, exact to degree 4 (Dunavant 1985): the error estimate of [`RULE7`].
const RULE6: [([f64; 3], f64); 6] = {
    const A1: f64 = 0.445_948_490_915_965;
    const B1: f64 = 0.108_103_018_168_070;
    const W1: f64 = 0.223_381_589_678_011;
    const A2: f64 = 0.091_576_213_509_771;
    const B2: f64 = 0.816_847_572_980_459;
    const W2: f64 = 0.109_951_743_655_322;
    [
        ([B1, A1, A1], W1),
        ([A1, B1, A1], W1),
        ([A1, A1, B1], W1),
        ([B2, A2, A2], W2),
        ([A2, B2, A2], W2),
        ([A2, A2, B2], W2),
    ]
};

/// The 3-point rule at (2/3, 1/6, 1/6) and its permutations, exact to degree 2 (Strang & Fix 1973).
const RULE3: [([f64; 3], f64); 3] = {
    const A: f64 = 2.0 / 3.0;
    const B: f64 = 1.0 / 6.0;
    const W: f64 = 1.0 / 3.0;
    [([A, B, B], W), ([B, A, B], W), ([B, B, A], W)]
};

/// What the reference solve produced.
#[derive(Clone, Debug)]
pub struct Reference {
    /// Converged radiosity per element, W/m².
    pub radiosity: Vec<Rgb>,
    /// Non-zero form factors `F_ij` (ordered pairs; each is stored once with its reciprocal).
    pub pairs: usize,
    /// Shadow rays cast.
    pub rays: u64,
    pub sweeps: usize,
    pub seconds: f64,
    /// Σ_j F_ij of the row with the largest sum (≤ 1 up to the quadrature tolerance).
    pub max_row_sum: f64,
}

/// A triangle with its unit normal and area (m²): an element or a part of one; or, with all
/// three corners at a point light and no normal or area, the light.
#[derive(Clone, Copy, Debug)]
struct Tri {
    v: [DVec3; 3],
    n: DVec3,
    area: f64,
}

impl Tri {
    fn point(p: DVec3) -> Tri {
        Tri { v: [p; 3], n: DVec3::ZERO, area: 0.0 }
    }

    fn is_point(&self) -> bool {
        self.area == 0.0
    }

    /// Where its shadow rays start or end: the 3-point rule's points, or the point.
    fn ray_ends(&self) -> &'static [[f64; 3]] {
        const POINT: [[f64; 3]; 1] = [[1.0, 0.0, 0.0]];
        const RULE: [[f64; 3]; 3] = [RULE3[0].0, RULE3[1].0, RULE3[2].0];
        if self.is_point() {
            &POINT
        } else {
            &RULE
        }
    }

    /// The weight of its rays' kernel values: its area (1 for a point).
    fn weight(&self) -> f64 {
        if self.is_point() {
            1.0
        } else {
            self.area
        }
    }

    /// The parts visibility is refined over: the midpoint subdivision (the point itself).
    fn parts(&self) -> Vec<Tri> {
        if self.is_point() {
            vec![*self]
        } else {
            self.split().to_vec()
        }
    }

    fn at(&self, b: [f64; 3]) -> DVec3 {
        self.v[0] * b[0] + self.v[1] * b[1] + self.v[2] * b[2]
    }

    fn centroid(&self) -> DVec3 {
        (self.v[0] + self.v[1] + self.v[2]) / 3.0
    }

    /// The largest distance from the centroid to a corner, m.
    fn radius(&self) -> f64 {
        let c = self.centroid();
        self.v.iter().map(|v| v.distance(c)).fold(0.0, f64::max)
    }

    /// Whether a ball of radius `r` about `p` is [`SEPARATION`] times their radii from the
    /// triangle's centroid: far enough for the kernel to be smooth between them.
    fn separated_from(&self, p: DVec3, r: f64) -> bool {
        p.distance(self.centroid()) > SEPARATION * (self.radius() + r)
    }

    /// The four triangles of the midpoint subdivision.
    fn split(&self) -> [Tri; 4] {
        let [a, b, c] = self.v;
        let (ab, bc, ca) = ((a + b) * 0.5, (b + c) * 0.5, (c + a) * 0.5);
        let t = |v| Tri { v, n: self.n, area: self.area * 0.25 };
        [t([a, ab, ca]), t([ab, b, bc]), t([ca, bc, c]), t([ab, bc, ca])]
    }
}

/// `cos θ_x cos θ_y / (π r²)` between point `x` (normal `nx`) and `y` (normal `ny`), m⁻²; zero
/// unless each is in front of the other.
fn kernel(x: DVec3, nx: DVec3, y: DVec3, ny: DVec3) -> f64 {
    let d = y - x;
    let (cx, cy) = (nx.dot(d), -ny.dot(d));
    let r2 = d.length_squared();
    if cx <= 0.0 || cy <= 0.0 || r2 <= 0.0 {
        return 0.0;
    }
    cx * cy / (PI * r2 * r2)
}

/// `Σ w f(at(b))` over `rule` on `t`, times its area.
fn quadrature(t: &Tri, rule: &Rule, f: &dyn Fn(DVec3) -> f64) -> f64 {
    rule.iter().map(|&(b, w)| w * f(t.at(b))).sum::<f64>() * t.area
}

/// `∫_t f` by globally adaptive quadrature: each part is integrated by the degree-5 rule, with its
/// difference from the degree-4 rule as its error estimate, and the part with the largest estimate
/// is split in four until the estimates sum to at most `tol` or [`MAX_SPLITS`] splits are made.
/// Where `f` peaks at a point `near` (the kernel's `1/r²` at a point close to `t`), a part not
/// [`SEPARATION`] radii from it counts its whole value as its error: both rules could miss a peak
/// narrower than their spacing and agree.
/// (Global rather than a fixed share of `tol` per part: near a singular edge the error per unit
/// area falls only slowly with the part's size, and a per-part share would refine it without end.)
fn adaptive(t: &Tri, f: &dyn Fn(DVec3) -> f64, coarse: &Rule, tol: f64, near: Option<DVec3>) -> f64 {
    let eval = |t: Tri| {
        let fine = quadrature(&t, &RULE7, f);
        let mut error = (fine - quadrature(&t, coarse, f)).abs();
        if near.is_some_and(|p| !t.separated_from(p, 0.0)) {
            error = error.max(fine.abs());
        }
        Part { error, value: fine, t }
    };
    let first = eval(*t);
    if first.error <= tol {
        return first.value;
    }
    let mut error = first.error;
    let mut parts = std::collections::BinaryHeap::from([first]);
    for _ in 0..MAX_SPLITS {
        let Some(worst) = parts.pop() else { break };
        error -= worst.error;
        for s in worst.t.split() {
            let p = eval(s);
            error += p.error;
            parts.push(p);
        }
        if error <= tol {
            break;
        }
    }
    parts.iter().map(|p| p.value).sum()
}

/// A part of an adaptive quadrature, ordered by its error estimate.
struct Part {
    error: f64,
    value: f64,
    t: Tri,
}

impl PartialEq for Part {
    fn eq(&self, o: &Self) -> bool {
        self.error.total_cmp(&o.error).is_eq()
    }
}

impl Eq for Part {}

impl PartialOrd for Part {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}

impl Ord for Part {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.error.total_cmp(&o.error)
    }
}

/// The unoccluded point-to-triangle factor `∫_b cos θ_x cos θ_y / (π r²) dA_y` from point `x`
/// (normal `nx`), to `tol`: Gauss points over `b`, subdivided where `x` is close.
fn point_factor(x: DVec3, nx: DVec3, b: &Tri, tol: f64) -> f64 {
    adaptive(b, &|y| kernel(x, nx, y, b.n), &RULE6, tol, Some(x))
}

/// The unoccluded `G = ∫_a ∫_b cos θ_x cos θ_y / (π r²) dA_y dA_x`, m², to `tol` (m², see
/// [`Settings::kernel_tolerance`]): the point factor integrated over `a` the same way, half the tolerance
/// for each of the two levels. Nested rather than a product rule over both triangles: for
/// triangles sharing an edge the kernel is singular there, but the point factor stays bounded (it
/// tends to ½ at a right-angled edge), so the outer integral converges.
fn kernel_integral(a: &Tri, b: &Tri, tol: f64) -> f64 {
    // Most pairs are far apart for their size, the kernel smooth over both: the product rules
    // settle them.
    if b.separated_from(a.centroid(), a.radius()) {
        let fine = product(a, b, &RULE7);
        if (fine - product(a, b, &RULE6)).abs() <= tol {
            return fine;
        }
    }
    let point_tol = 0.5 * tol / a.area;
    adaptive(a, &|x| point_factor(x, a.n, b, point_tol), &RULE3, 0.5 * tol, None)
}

/// `∫_a ∫_b kernel` by the product of `rule` with itself, m².
fn product<const N: usize>(a: &Tri, b: &Tri, rule: &[([f64; 3], f64); N]) -> f64 {
    let ys = rule.map(|(bb, w)| (b.at(bb), w));
    let mut sum = 0.0;
    for &(ba, wa) in rule {
        let x = a.at(ba);
        sum += wa * ys.iter().map(|&(y, wb)| wb * kernel(x, a.n, y, b.n)).sum::<f64>();
    }
    sum * a.area * b.area
}

/// Whether `p` lies on triangle `v` (unit normal `n`, counter-clockwise about it) to within `tol`, m.
fn on_triangle(p: DVec3, v: &[DVec3; 3], n: DVec3, tol: f64) -> bool {
    n.dot(p - v[0]).abs() <= tol
        && (0..3).all(|k| {
            let (a, b) = (v[k], v[(k + 1) % 3]);
            // (b − a) × n points out of the triangle across edge a–b.
            (b - a).cross(n).normalize_or_zero().dot(p - a) <= tol
        })
}

/// An input triangle as an occluder, in the form the Möller–Trumbore test wants.
#[derive(Clone, Copy, Debug)]
struct Occluder {
    v0: DVec3,
    e1: DVec3,
    e2: DVec3,
    /// `|e1 × e2|` (twice the area, m²).
    scale: f64,
    /// Unit normal (either side) and bounding box.
    normal: DVec3,
    lo: DVec3,
    hi: DVec3,
}

impl Occluder {
    fn new(v: [DVec3; 3]) -> Option<Occluder> {
        let (e1, e2) = (v[1] - v[0], v[2] - v[0]);
        let c = e1.cross(e2);
        let scale = c.length();
        (scale > 0.0 && scale.is_finite()).then(|| Occluder {
            v0: v[0],
            e1,
            e2,
            scale,
            normal: c / scale,
            lo: v[0].min(v[1]).min(v[2]),
            hi: v[0].max(v[1]).max(v[2]),
        })
    }

    /// Whether the open segment `o + t d`, `0 < t < 1`, crosses the triangle (Möller & Trumbore
    /// 1997). Edges count as inside, so a ray cannot slip between two triangles of a solid.
    fn blocks(&self, o: DVec3, d: DVec3) -> bool {
        let p = d.cross(self.e2);
        let det = self.e1.dot(p);
        if det.abs() <= PARALLEL * d.length() * self.scale {
            return false;
        }
        let inv = 1.0 / det;
        let s = o - self.v0;
        let u = s.dot(p) * inv;
        if !(0.0..=1.0).contains(&u) {
            return false;
        }
        let q = s.cross(self.e1);
        let v = d.dot(q) * inv;
        if v < 0.0 || u + v > 1.0 {
            return false;
        }
        let t = self.e2.dot(q) * inv;
        t > 0.0 && t < 1.0
    }

    fn vertices(&self) -> [DVec3; 3] {
        [self.v0, self.v0 + self.e1, self.v0 + self.e2]
    }

    /// Whether the triangle touches `t` at a corner of either, to within `lift` (a contact: a block
    /// on a floor, a wall meeting another). The shadows it casts on `t` then start at that corner,
    /// where the few rays of a pair could all miss them.
    fn touches(&self, t: &Tri, lift: f64) -> bool {
        let tol = CONTACT * lift;
        let (v, w) = (self.vertices(), t.v);
        w.iter().any(|&p| on_triangle(p, &v, self.normal, tol)) || v.iter().any(|&p| on_triangle(p, &w, t.n, tol))
    }

    /// Whether a segment between two points of the convex hull of `pts` (each end moved by at most
    /// `lift`) can cross the triangle: the hull's box meets the triangle's, and the hull has points
    /// on both sides of its plane. A cheap exact-or-conservative filter, not an approximation.
    fn may_block(&self, pts: &[DVec3], lift: f64) -> bool {
        let (mut lo, mut hi) = (DVec3::INFINITY, DVec3::NEG_INFINITY);
        let (mut above, mut below) = (false, false);
        for p in pts {
            lo = lo.min(*p);
            hi = hi.max(*p);
            let d = self.normal.dot(*p - self.v0);
            above |= d > lift;
            below |= d < -lift;
        }
        above && below && (self.lo - hi).max_element() <= 2.0 * lift && (lo - self.hi).max_element() <= 2.0 * lift
    }
}

/// The scene's input triangles and, per element, which of them rise in front of it: only those can
/// block a ray that leaves it into its hemisphere.
struct Occlusion {
    occluders: Vec<Occluder>,
    /// Bit `k` of element `i`'s `words` words at `mask[i * words..]`: occluder `k` may block.
    mask: Vec<u64>,
    words: usize,
    /// Ray ends are lifted off their elements by this, m.
    lift: f64,
    /// [`Settings::visibility_depth`].
    depth: u32,
}

impl Occlusion {
    fn new(scene: &Scene, tris: &[Tri], extent: f64, depth: u32) -> Self {
        let occluders: Vec<Occluder> = scene
            .surfaces
            .iter()
            .flat_map(|s| {
                s.triangles.iter().filter_map(|t| {
                    Occluder::new(t.map(|i| s.positions.get(i as usize).map_or(DVec3::NAN, |p| p.as_dvec3())))
                })
            })
            .collect();
        let lift = LIFT * extent;
        let words = occluders.len().div_ceil(64).max(1);
        let mut mask = vec![0u64; tris.len() * words];
        mask.par_chunks_mut(words).zip(tris).for_each(|(m, t)| {
            let c = t.centroid();
            for (k, o) in occluders.iter().enumerate() {
                if [o.v0, o.v0 + o.e1, o.v0 + o.e2].iter().any(|p| t.n.dot(*p - c) > lift) {
                    m[k / 64] |= 1 << (k % 64);
                }
            }
        });
        Occlusion { occluders, mask, words, lift, depth }
    }

    fn mask(&self, i: usize) -> &[u64] {
        &self.mask[i * self.words..(i + 1) * self.words]
    }

    /// The occluders in both masks that [`Occluder::may_block`] segments among `pts`.
    fn candidates(&self, pts: &[DVec3], ma: &[u64], mb: Option<&[u64]>, out: &mut Vec<u32>) {
        out.clear();
        for (w, &bits) in ma.iter().enumerate() {
            let mut bits = bits & mb.map_or(u64::MAX, |m| m[w]);
            while bits != 0 {
                let k = w * 64 + bits.trailing_zeros() as usize;
                bits &= bits - 1;
                if self.occluders[k].may_block(pts, self.lift) {
                    out.push(k as u32);
                }
            }
        }
    }

    /// The candidates that may still block among `pts` (a part of the pair `from` was made for).
    fn narrow(&self, from: &[u32], pts: &[DVec3]) -> Vec<u32> {
        from.iter().copied().filter(|&k| self.occluders[k as usize].may_block(pts, self.lift)).collect()
    }

    /// Whether none of `candidates` blocks the segment from `a` to `b`.
    fn clear(&self, a: DVec3, b: DVec3, candidates: &[u32]) -> bool {
        let d = b - a;
        candidates.iter().all(|&k| !self.occluders[k as usize].blocks(a, d))
    }
}

/// Kernel-weighted visibility of a pair of (parts of) elements: Σ w·kernel over the rays that are
/// clear and over all, and the same two as plain ray counts (for parts whose kernel is zero at
/// every ray, e.g. a sliver in front of the other's plane).
#[derive(Clone, Copy, Default)]
struct Seen {
    clear: f64,
    total: f64,
    clear_rays: u32,
    rays: u32,
}

impl std::ops::AddAssign for Seen {
    fn add_assign(&mut self, o: Seen) {
        self.clear += o.clear;
        self.total += o.total;
        self.clear_rays += o.clear_rays;
        self.rays += o.rays;
    }
}

impl Seen {
    fn fraction(&self) -> f64 {
        if self.total > 0.0 {
            self.clear / self.total
        } else if self.rays > 0 {
            f64::from(self.clear_rays) / f64::from(self.rays)
        } else {
            1.0
        }
    }

    /// Weights a part's sums by `w` (its area, or the product of two): kernel values are per
    /// unit area.
    fn weighted(mut self, w: f64) -> Seen {
        self.clear *= w;
        self.total *= w;
        self
    }

    fn mixed(&self) -> bool {
        self.clear_rays > 0 && self.clear_rays < self.rays
    }
}

/// The kernel-weighted visibility between parts `a` and `b` through `candidates`: rays between the
/// 3-point rule's points of both (9 rays; 3 from a point light), weighted by `k(x, y)`. Where they
/// disagree (a penumbra), or a candidate touches either part (its shadow starts there, where the
/// rule's points might all miss it), both parts are split in four and the rays repeated, down to
/// [`Settings::visibility_depth`] levels. Parts no candidate may block count as clear without rays; the
/// rays cast are added to `cast`.
fn visibility(
    occ: &Occlusion,
    (a, b): (&Tri, &Tri),
    k: &dyn Fn(DVec3, DVec3) -> f64,
    candidates: &[u32],
    depth: u32,
    cast: &mut u64,
) -> Seen {
    let mut seen = Seen::default();
    for &bx in a.ray_ends() {
        let x = a.at(bx);
        for &by in b.ray_ends() {
            let y = b.at(by);
            let w = k(x, y);
            seen.rays += 1;
            seen.total += w;
            if candidates.is_empty() || occ.clear(x + a.n * occ.lift, y + b.n * occ.lift, candidates) {
                seen.clear_rays += 1;
                seen.clear += w;
            }
        }
    }
    if !candidates.is_empty() {
        *cast += u64::from(seen.rays);
    }
    let touching = || {
        candidates.iter().any(|&c| {
            let o = &occ.occluders[c as usize];
            o.touches(a, occ.lift) || o.touches(b, occ.lift)
        })
    };
    if depth >= occ.depth || !(seen.mixed() || touching()) {
        // Kernel values are per unit area of each part.
        return seen.weighted(a.weight() * b.weight());
    }
    let mut sum = Seen::default();
    for x in &a.parts() {
        for y in &b.parts() {
            let ends = [x.v, y.v].concat();
            sum += visibility(occ, (x, y), k, &occ.narrow(candidates, &ends), depth + 1, cast);
        }
    }
    sum
}

/// `G_ij = A_i F_ij` (m²) for every `j > i` with a non-zero factor, and the rays cast.
fn row(
    tris: &[Tri],
    occ: &Occlusion,
    tolerance: f64,
    same_face: &dyn Fn(usize, usize) -> bool,
    i: usize,
) -> (Vec<(u32, f32)>, u64) {
    let a = &tris[i];
    let ca = a.centroid();
    let mut out = Vec::new();
    let mut rays = 0u64;
    let mut candidates = Vec::new();
    for (j, b) in tris.iter().enumerate().skip(i + 1) {
        if same_face(i, j) {
            continue;
        }
        let cb = b.centroid();
        // Entirely behind (or in) the other's plane: nothing passes either way.
        if b.v.iter().all(|p| a.n.dot(*p - ca) <= occ.lift) || a.v.iter().all(|p| b.n.dot(*p - cb) <= occ.lift) {
            continue;
        }
        let scale = a.area * b.area / (PI * ca.distance_squared(cb));
        let unoccluded = kernel_integral(a, b, tolerance * scale);
        if unoccluded <= 0.0 {
            continue;
        }
        let pts = [a.v[0], a.v[1], a.v[2], b.v[0], b.v[1], b.v[2]];
        occ.candidates(&pts, occ.mask(i), Some(occ.mask(j)), &mut candidates);
        let fraction = if candidates.is_empty() {
            1.0
        } else {
            let k = |x, y| kernel(x, a.n, y, b.n);
            visibility(occ, (a, b), &k, &candidates, 0, &mut rays).fraction()
        };
        let g = unoccluded * fraction;
        if g > 0.0 {
            out.push((j as u32, g as f32));
        }
    }
    (out, rays)
}

/// Mean irradiance (W/m², per channel) of element `t` from point light `light`:
/// `(1/A) ∫ I · falloff · cos θ_y / r² · V dA`, the integral adaptive as for a point factor, the
/// visibility as for pairs.
fn light_irradiance(occ: &Occlusion, tolerance: f64, light: &PointLight, t: &Tri, mask: &[u64]) -> (Rgb, u64) {
    let p = light.position.as_dvec3();
    let k = |y: DVec3| {
        let d = y - p;
        let r2 = d.length_squared();
        let cos = -t.n.dot(d);
        if cos <= 0.0 || r2 <= 0.0 {
            return 0.0;
        }
        let falloff = light.spot.map_or(1.0, |s| f64::from(s.falloff((d / r2.sqrt()).as_vec3())));
        falloff * cos / (r2 * r2.sqrt())
    };
    let r2 = t.centroid().distance_squared(p);
    let unoccluded = adaptive(t, &k, &RULE6, tolerance * t.area / r2.max(1e-300), Some(p));
    if unoccluded <= 0.0 {
        return (Rgb::ZERO, 0);
    }
    let mut candidates = Vec::new();
    occ.candidates(&[p, t.v[0], t.v[1], t.v[2]], mask, None, &mut candidates);
    let mut cast = 0;
    let seen = visibility(occ, (&Tri::point(p), t), &|_, y| k(y), &candidates, 0, &mut cast);
    (light.intensity * (unoccluded * seen.fraction() / t.area), cast)
}

/// Solves the radiosity of `mesh`, the elements of `scene`, independently of the progressive
/// solver (see the module docs), at the default [`Settings`].
pub fn solve(scene: &Scene, mesh: &Mesh) -> Reference {
    solve_with(scene, mesh, &Settings::default())
}

/// [`solve`] with other settings.
pub fn solve_with(scene: &Scene, mesh: &Mesh, settings: &Settings) -> Reference {
    let start = Instant::now();
    let n = mesh.elements.len();
    let tris: Vec<Tri> = mesh
        .elements
        .iter()
        .map(|e| {
            let v = mesh.polygon(e);
            let c = (v[1] - v[0]).cross(v[2] - v[0]);
            Tri { v, n: c.normalize_or_zero(), area: 0.5 * c.length() }
        })
        .collect();
    // The size of what the elements cover, not of every position: meshing can leave positions no
    // face uses (far from the scene), and a lift scaled to those swallowed a light 1 mm below the
    // ceiling (the ceiling behind it came out lit).
    let extent = {
        let mut b = crate::scene::Bounds::empty();
        tris.iter().flat_map(|t| t.v).for_each(|p| b.grow(p));
        b.diagonal()
    };
    let occ = Occlusion::new(scene, &tris, extent.max(1e-9), settings.visibility_depth);
    let tolerance = settings.kernel_tolerance;

    // Sources: E = π L_e and ρ from the material, computed here rather than taken from the mesh so
    // that a slip in meshing's conversion shows; texture means over an element are meshing's alone.
    let (emission, reflectance): (Vec<Rgb>, Vec<Rgb>) = mesh
        .elements
        .iter()
        .map(|e| {
            let m = mesh.surfaces.get(e.surface as usize).and_then(|s| scene.materials.get(s.material));
            match m {
                Some(m) => (
                    if m.textures.emissive.is_some() { e.emission.0 } else { m.emission.0 * PI },
                    if m.textures.base_color.is_some() { e.reflectance } else { m.reflectance },
                ),
                None => (e.emission.0, e.reflectance),
            }
        })
        .unzip();
    let lit: Vec<(Rgb, u64)> = (0..n)
        .into_par_iter()
        .map(|i| {
            scene.lights.points.iter().fold((Rgb::ZERO, 0), |(h, r), light| {
                let (dh, dr) = light_irradiance(&occ, tolerance, light, &tris[i], occ.mask(i));
                (h + dh, r + dr)
            })
        })
        .collect();
    let source: Vec<Rgb> = (0..n).map(|i| emission[i] + reflectance[i] * lit[i].0).collect();

    let same_face = |i: usize, j: usize| mesh.elements[i].face == mesh.elements[j].face;
    let rows: Vec<(Vec<(u32, f32)>, u64)> =
        (0..n).into_par_iter().with_max_len(1).map(|i| row(&tris, &occ, tolerance, &same_face, i)).collect();
    let rays = rows.iter().map(|r| r.1).sum::<u64>() + lit.iter().map(|l| l.1).sum::<u64>();
    let rows: Vec<Vec<(u32, f32)>> = rows.into_iter().map(|r| r.0).collect();
    let pairs = 2 * rows.iter().map(Vec::len).sum::<usize>();
    let mut row_sum = vec![0.0f64; n];
    for (i, r) in rows.iter().enumerate() {
        for &(j, g) in r {
            row_sum[i] += f64::from(g) / tris[i].area;
            row_sum[j as usize] += f64::from(g) / tris[j as usize].area;
        }
    }
    let max_row_sum = row_sum.iter().copied().fold(0.0, f64::max);

    // Gauss–Seidel: B_i = S_i + (ρ_i / A_i) Σ_j G_ij B_j, the j < i part (already updated this
    // sweep) pushed into `lower` as each B_j is found, the j > i part read from row i.
    let mut b = source.clone();
    let mut lower = vec![Rgb::ZERO; n];
    let mut sweeps = 0;
    for _ in 0..MAX_SWEEPS {
        sweeps += 1;
        lower.iter_mut().for_each(|l| *l = Rgb::ZERO);
        let (mut change, mut scale) = (0.0f64, 0.0f64);
        for (i, r) in rows.iter().enumerate() {
            let upper = r.iter().fold(Rgb::ZERO, |acc, &(j, g)| acc + b[j as usize] * f64::from(g));
            let new = source[i] + reflectance[i] * (lower[i] + upper) / tris[i].area;
            change = change.max((new - b[i]).map(f64::abs).max_channel());
            scale = scale.max(new.max_channel());
            b[i] = new;
            for &(j, g) in r {
                lower[j as usize] += new * f64::from(g);
            }
        }
        if change <= SWEEP_TOLERANCE * scale.max(1e-300) {
            break;
        }
    }
    Reference { radiosity: b, pairs, rays, sweeps, seconds: start.elapsed().as_secs_f64(), max_row_sum }
}

/// Area-weighted relative RMS difference `‖a − r‖ / ‖r‖` of element radiosity (all channels), the
/// element error reported against the reference.
pub fn element_error(mesh: &Mesh, a: &[Rgb], r: &[Rgb]) -> f64 {
    let mut num = 0.0;
    let mut den = 0.0;
    for ((e, x), y) in mesh.elements.iter().zip(a).zip(r) {
        let d = *x - *y;
        num += e.area * (d.r * d.r + d.g * d.g + d.b * d.b);
        den += e.area * (y.r * y.r + y.g * y.g + y.b * y.b);
    }
    if den > 0.0 {
        (num / den).sqrt()
    } else {
        0.0
    }
}

/// The largest relative difference of per-surface mean radiosity (front sides, channel sum), the
/// surface error reported against the reference.
pub fn surface_error(mesh: &Mesh, a: &[Rgb], r: &[Rgb]) -> f64 {
    let n = mesh.surfaces.len();
    let mut acc = vec![(0.0f64, 0.0f64, 0.0f64); n];
    for ((e, x), y) in mesh.elements.iter().zip(a).zip(r) {
        if e.side == Side::Front {
            let s = &mut acc[e.surface as usize];
            s.0 += e.area * x.sum();
            s.1 += e.area * y.sum();
            s.2 += e.area;
        }
    }
    acc.iter().filter(|s| s.1 > 0.0).map(|s| ((s.0 - s.1) / s.1).abs()).fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analytic::{parallel_rectangles, perpendicular_rectangles};
    use crate::color::Radiance;
    use crate::mesh::MeshSettings;
    use crate::scene::{Material, Scene};
    use glam::Vec3;

    fn quad(s: &mut Scene, m: usize, o: Vec3, u: Vec3, v: Vec3) {
        s.add_surface("q", m, vec![o, o + u, o + u + v, o + v], vec![[0, 1, 2], [0, 2, 3]]).unwrap();
    }

    fn material(rho: f64, radiance: f64) -> Material {
        Material {
            source: None,
            reflectance: Rgb::splat(rho),
            emission: Radiance(Rgb::splat(radiance)),
            double_sided: false,
            textures: Default::default(),
        }
    }

    fn plates(perpendicular: bool) -> Scene {
        let mut s = Scene::new();
        let light = s.add_material(material(0.0, 1.0));
        let grey = s.add_material(material(0.5, 0.0));
        quad(&mut s, light, Vec3::ZERO, Vec3::X, Vec3::Y);
        if perpendicular {
            quad(&mut s, grey, Vec3::Y, Vec3::X, Vec3::Z);
        } else {
            quad(&mut s, grey, Vec3::Z, Vec3::Y, Vec3::X);
        }
        s
    }

    /// Area mean of `b` over the elements of `surface`.
    fn mean(mesh: &Mesh, b: &[Rgb], surface: u32) -> f64 {
        let (mut sum, mut area) = (0.0, 0.0);
        for (e, v) in mesh.elements.iter().zip(b) {
            if e.surface == surface {
                sum += v.r * e.area;
                area += e.area;
            }
        }
        sum / area
    }

    /// Each rule integrates the monomials `x^p y^q` over the unit right triangle exactly up to its
    /// degree: `∫ x^p y^q = p! q! / (p + q + 2)!`.
    #[test]
    fn quadrature_rules_are_exact_to_their_degree() {
        let fact = |n: u32| (1..=n).map(f64::from).product::<f64>();
        let t = Tri { v: [DVec3::ZERO, DVec3::X, DVec3::Y], n: DVec3::Z, area: 0.5 };
        let rules: [(&Rule, u32); 3] = [(&RULE7, 5), (&RULE6, 4), (&RULE3, 2)];
        for (rule, degree) in rules {
            assert!((rule.iter().map(|r| r.1).sum::<f64>() - 1.0).abs() < 1e-14);
            for p in 0..=degree {
                for q in 0..=degree - p {
                    let exact = fact(p) * fact(q) / fact(p + q + 2);
                    let got = quadrature(&t, rule, &|x| x.x.powi(p as i32) * x.y.powi(q as i32));
                    assert!((got - exact).abs() < 1e-14, "degree {degree}: x^{p} y^{q}: {got} vs {exact}");
                }
            }
            // And not beyond it (so the error estimates compare rules of different orders).
            let p = degree + 1;
            let got = quadrature(&t, rule, &|x| x.x.powi(p as i32));
            assert!((got - fact(p) * 2.0 / fact(p + 2)).abs() > 1e-6, "degree {degree}");
        }
    }

    #[test]
    fn matches_howell_for_parallel_and_perpendicular_plates() {
        // The perpendicular plates share an edge: the kernel's singular case.
        for (perp, exact) in
            [(false, parallel_rectangles(1.0, 1.0, 1.0)), (true, perpendicular_rectangles(1.0, 1.0, 1.0))]
        {
            for elements in [4, 256] {
                let scene = plates(perp);
                let mesh = Mesh::build(&scene, &MeshSettings::new(elements));
                let r = solve(&scene, &mesh);
                // Receiver mean radiosity = ρ F₂₁ E₁ with E₁ = π and F₂₁ = F₁₂ (equal areas).
                let got = mean(&mesh, &r.radiosity, 1) / (0.5 * PI);
                let error = got / exact - 1.0;
                println!(
                    "perpendicular {perp}, {} elements: F = {got:.7}, exact {exact:.7}: {error:.1e}",
                    mesh.elements.len()
                );
                // Measured: at most 3.7e-6 (parallel plates, 4 elements).
                assert!(error.abs() < 1e-5, "perpendicular {perp}: {got} vs {exact}");
                assert!(r.max_row_sum <= 1.0);
            }
        }
    }

    /// A closed cube (uniform E and ρ) is a furnace: B = E / (1 − ρ) everywhere, which needs every
    /// row to sum to 1, the rows of elements along the edges and corners included.
    #[test]
    fn a_closed_cube_is_a_furnace() {
        let mut s = Scene::new();
        let m = s.add_material(material(0.5, 1.0 / PI));
        let (x, y, z) = (Vec3::X, Vec3::Y, Vec3::Z);
        for (o, u, v) in [(Vec3::ZERO, y, z), (x, z, y), (Vec3::ZERO, z, x), (y, x, z), (Vec3::ZERO, x, y), (z, y, x)] {
            quad(&mut s, m, o, u, v);
        }
        let mesh = Mesh::build(&s, &MeshSettings::new(384));
        let r = solve(&s, &mesh);
        let worst = r.radiosity.iter().map(|b| (b.r / 2.0 - 1.0).abs()).fold(0.0, f64::max);
        println!(
            "{} elements: worst |B/B_exact − 1| = {worst:.2e}, max row sum {}",
            mesh.elements.len(),
            r.max_row_sum
        );
        // Measured: 3.4e-6 and 1 + 4.6e-6.
        assert!(worst < 1e-5, "{worst}");
        assert!((r.max_row_sum - 1.0).abs() < 1e-5, "{}", r.max_row_sum);
    }

    /// The Cornell box (its input triangles cut at contacts, as the progressive solver's meshes
    /// are): the default settings against a kernel ten times finer and one more level of
    /// visibility refinement, element radiosity, area-weighted relative RMS.
    #[test]
    fn the_reference_solver_converges() {
        let scene = crate::scene::load_slice(
            crate::DEFAULT_SCENE,
            &crate::scene::NoExternal,
            crate::DEFAULT_SCENE_NAME,
            &Default::default(),
        )
        .unwrap();
        let mesh = Mesh::build(&scene, &MeshSettings::new(250));
        let coarse = solve(&scene, &mesh);
        let fine = Settings { kernel_tolerance: KERNEL_TOLERANCE / 10.0, visibility_depth: VISIBILITY_DEPTH + 1 };
        let fine = solve_with(&scene, &mesh, &fine);
        let change = element_error(&mesh, &coarse.radiosity, &fine.radiosity);
        println!(
            "{} elements: {:.4} % ({} and {} rays, {:.1} and {:.1} s)",
            mesh.elements.len(),
            100.0 * change,
            coarse.rays,
            fine.rays,
            coarse.seconds,
            fine.seconds
        );
        // Measured: 0.115 % (240 elements; at 1 988 elements 0.020 %).
        assert!(change < 0.003, "{change}");
    }

    /// A small light at z = 0 facing +z (surface 0) and a wide grey receiver at z = 1 facing −z
    /// (surface 1), and the grey material.
    fn light_under_plate() -> (Scene, usize) {
        let mut s = Scene::new();
        let light = s.add_material(material(0.0, 1.0));
        let grey = s.add_material(material(0.5, 0.0));
        quad(&mut s, light, Vec3::new(0.45, 0.45, 0.0), Vec3::X * 0.1, Vec3::Y * 0.1);
        quad(&mut s, grey, Vec3::new(-1.0, -1.0, 1.0), Vec3::Y * 3.0, Vec3::X * 3.0);
        (s, grey)
    }

    /// A plate over an emitter with a blocker between: the part of the plate in the blocker's
    /// shadow gets nothing, the rest what an unblocked plate would.
    #[test]
    fn an_occluder_casts_a_shadow_and_a_covered_element_is_dark() {
        let (mut s, _) = light_under_plate();
        // A blocker at z = 0.5 over the light's +x half of the sky.
        let blocker = s.add_material(material(0.0, 0.0));
        quad(&mut s, blocker, Vec3::new(0.5, -1.0, 0.5), Vec3::Y * 3.0, Vec3::X * 2.0);
        let mesh = Mesh::build(&s, &MeshSettings::new(600));
        let r = solve(&s, &mesh);
        for (e, b) in mesh.elements.iter().zip(&r.radiosity) {
            if e.surface != 1 {
                continue;
            }
            // Every point of the light is within 0.05 of x = 0.5; its shadow edge at z = 1 runs
            // within 0.1 of x = 0.5.
            let poly = mesh.polygon(e);
            if poly.iter().all(|p| p.x > 0.6) {
                assert_eq!(b.r, 0.0, "{:?}", e.centroid);
            }
            if poly.iter().all(|p| p.x < 0.4) {
                assert!(b.r > 0.0, "{:?}", e.centroid);
            }
        }
    }

    /// The lift of ray ends scales with what the elements cover, not with every mesh position:
    /// one no face uses, 1 000 km off, once made the lift swallow the gap between the Cornell
    /// light and the ceiling (the ceiling behind the light came out lit).
    #[test]
    fn a_position_no_face_uses_changes_nothing() {
        let (mut s, grey) = light_under_plate();
        // A blocker 1 cm in front of the receiver.
        quad(&mut s, grey, Vec3::new(0.5, -1.0, 0.99), Vec3::Y * 3.0, Vec3::X * 2.0);
        let mut mesh = Mesh::build(&s, &MeshSettings::new(400));
        let before = solve(&s, &mesh).radiosity;
        mesh.positions.push(glam::DVec3::splat(1e6));
        let after = solve(&s, &mesh).radiosity;
        assert_eq!(before, after);
    }

    /// A point light over the centre of a square: its mean irradiance is `I Ω / A` with the
    /// rectangle's solid angle `Ω = 4 asin(ab / √((a² + 4d²)(b² + 4d²)))`.
    #[test]
    fn a_point_light_gives_the_solid_angle() {
        let mut s = plates(false);
        s.materials[0].emission = Radiance::default();
        s.lights.points.push(PointLight {
            node: crate::scene::Named { index: 0, name: None },
            position: Vec3::new(0.5, 0.5, 0.3),
            intensity: Rgb::ONE,
            spot: None,
        });
        let mesh = Mesh::build(&s, &MeshSettings::new(64));
        let r = solve(&s, &mesh);
        // Surface 1 (the grey plate at z = 1, ρ = 0.5) is 0.7 from the light.
        let omega = 4.0 * (1.0f64 / ((1.0 + 4.0 * 0.49) * (1.0 + 4.0 * 0.49))).sqrt().asin();
        let mut direct = 0.0;
        let mut area = 0.0;
        for (e, b) in mesh.elements.iter().zip(&r.radiosity) {
            if e.surface == 1 {
                direct += b.r * e.area;
                area += e.area;
            }
        }
        // The dark plate (ρ = 0) reflects nothing back, so B is the direct light alone.
        let got = direct / 0.5;
        println!("Ω {got:.7} against {omega:.7}: {:.1e}", got / omega - 1.0);
        assert!((area - 1.0).abs() < 1e-12);
        // Measured: 2.3e-7.
        assert!((got / omega - 1.0).abs() < 1e-6, "{got} against {omega}");
    }
}
