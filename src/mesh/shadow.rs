//! Meshing to hard shadows: where a sun's or a point light's direct light is cut off by a
//! silhouette edge, the receiving surface gets an element edge, and display smoothing stops there.
//!
//! Direct light from a source of no size (a directional light, a point light) is discontinuous in
//! value across the shadow of every silhouette edge (a D⁰ discontinuity: Heckbert 1992,
//! "Discontinuity meshing for radiosity"; Lischinski, Tampieri & Greenberg 1992). A uniform mesh
//! puts the shadow line through the middle of elements: each straddling element takes the mean of
//! lit and unlit, and Gouraud shading smears that over two elements on either side. Cutting the input
//! triangles along the line first (the cuts join the contact cuts of [`super::contact`]) lets the
//! refinement that follows put element edges on it, and splitting smoothing groups along the line
//! ([`LineIndex::side_mask`]) keeps the two sides' vertex values apart, so the shadow's edge is sharp
//! at any element size.
//!
//! A silhouette edge (as seen from the source) is an edge of the welded input whose faces do not
//! all face the source, or that has one face (the rim of an open surface). The shadow line it
//! throws on a receiving triangle is the edge's projection from the source onto the receiver's
//! plane — along the sun's direction, or from the light's position — of the part of the edge in
//! front of that plane, clipped to the triangle. Lines are not tested for occlusion: a line that
//! falls where another blocker already shadows both sides costs a few elements, nothing else.

use super::contact::{clip_to_triangle, Clip, Plane};
use super::refine::Tri;
use glam::DVec3;
use std::collections::HashMap;

/// A source of direct light with no size, whose shadows are hard, or a corner of an area light.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Caster {
    /// A directional light: the unit direction its light travels.
    Direction(DVec3),
    /// A point (or spot) light's position, metres.
    Point(DVec3),
    /// A corner of an emitting triangle (metres) and the triangle's unit normal. An area light's
    /// penumbra is bounded by the shadows its corners throw (the EV events of Heckbert 1992 and
    /// Lischinski et al. 1992, taken at the light's vertices): its direct light is continuous
    /// across them but bends there (D¹/D² discontinuities), so they are cut along, for element
    /// edges where the penumbra starts and ends, and recorded as no [`Discontinuity`]: smoothing
    /// goes across. Only what lies in front of the emitter's plane casts and receives.
    Corner(DVec3, DVec3),
}

/// A line on a plane along which direct light may jump: the shadow of one silhouette edge, unclipped
/// by the receiving triangles (so one line runs across all the coplanar triangles it cuts).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Discontinuity {
    pub a: DVec3,
    pub b: DVec3,
    /// Unit normal of the receiving plane.
    pub normal: DVec3,
}

/// What [`shadow_cuts`] finds.
#[derive(Clone, Debug, Default)]
pub struct ShadowCuts {
    /// Per input triangle, the segments to cut it along (already clipped to it).
    pub segments: Vec<Vec<[DVec3; 2]>>,
    /// The distinct lines the segments lie on.
    pub lines: Vec<Discontinuity>,
    /// Silhouette edges over all casters.
    pub silhouettes: usize,
    /// Casters skipped because edges × triangles exceeded [`MAX_TESTS`].
    pub skipped: usize,
}

/// Most silhouette edge × triangle box tests for one caster. Above it (a tessellated object of
/// hundreds of thousands of triangles under a sun) the caster's shadows are left to the mesh as it is.
pub const MAX_TESTS: usize = 50_000_000;

/// Shadow lines of `casters` on `tris` (see the module docs), on the sides that can receive the
/// light (a one-sided triangle's front; both sides of a `two_sided` one). `planes` are the triangles' planes;
/// `extent` the scene's bounding-box diagonal; `clip` how segments are clipped (`clip.snap`: the
/// distance below which points coincide).
pub(super) fn shadow_cuts(
    positions: &[DVec3],
    tris: &[Tri],
    planes: &[Plane],
    casters: &[Caster],
    two_sided: &dyn Fn(&Tri) -> bool,
    extent: f64,
    clip: Clip,
) -> ShadowCuts {
    let snap = clip.snap;
    let mut out = ShadowCuts { segments: vec![Vec::new(); tris.len()], ..ShadowCuts::default() };
    if casters.is_empty() || tris.is_empty() {
        return out;
    }
    let mut edges: Vec<((u32, u32), Vec<u32>)> = edge_faces(tris).into_iter().collect();
    edges.sort_unstable_by_key(|e| e.0);
    let boxes: Vec<(DVec3, DVec3)> = tris
        .iter()
        .map(|t| {
            let p = t.v.map(|i| positions[i as usize]);
            (p[0].min(p[1]).min(p[2]) - DVec3::splat(snap), p[0].max(p[1]).max(p[2]) + DVec3::splat(snap))
        })
        .collect();
    // Lines are kept within the scene's box (a point light's shadows can run out to infinity).
    let bounds = positions.iter().fold((positions[0], positions[0]), |(lo, hi), &p| (lo.min(p), hi.max(p)));
    let bounds = (bounds.0 - DVec3::splat(16.0 * snap), bounds.1 + DVec3::splat(16.0 * snap));
    let mut seen: HashMap<[i64; 6], ()> = HashMap::new();
    let quantum = (snap * 1e3).max(f64::MIN_POSITIVE);
    for &caster in casters {
        // A corner casts as a point, in front of its emitter only, and leaves no line behind.
        let (caster, emitter) = match caster {
            Caster::Corner(at, n) => (Caster::Point(at), Some((at, n))),
            c => (c, None),
        };
        let ahead = |x: DVec3| emitter.is_none_or(|(at, n)| n.dot(x - at) > snap);
        // Whether a face faces the source (edge-on counts as not).
        let faces_source = |t: usize, at: DVec3| {
            let toward = match caster {
                Caster::Direction(d) => -d,
                Caster::Point(l) | Caster::Corner(l, _) => l - at,
            };
            planes[t].n.dot(toward) > 1e-12 * toward.length()
        };
        let silhouettes: Vec<(DVec3, DVec3)> = edges
            .iter()
            .filter_map(|((a, b), faces)| {
                let (p, q) = (positions[*a as usize], positions[*b as usize]);
                let mid = 0.5 * (p + q);
                let facing = faces.iter().filter(|&&t| faces_source(t as usize, mid)).count();
                let silhouette = faces.len() == 1 || (facing > 0 && facing < faces.len());
                (silhouette && (ahead(p) || ahead(q))).then_some((p, q))
            })
            .collect();
        if silhouettes.len().saturating_mul(tris.len()) > MAX_TESTS {
            out.skipped += 1;
            continue;
        }
        out.silhouettes += silhouettes.len();
        for &(p, q) in &silhouettes {
            // Where the shadow can fall: the edge swept away from the source across the scene.
            let away = |x: DVec3| match caster {
                Caster::Direction(d) => d * extent,
                Caster::Point(l) | Caster::Corner(l, _) => (x - l).normalize_or_zero() * extent,
            };
            let (lo, hi) = {
                let c = [p, q, p + away(p), q + away(q)];
                (c.iter().fold(c[0], |m, &x| m.min(x)), c.iter().fold(c[0], |m, &x| m.max(x)))
            };
            for (r, (blo, bhi)) in boxes.iter().enumerate() {
                if !(blo.cmple(hi).all() && lo.cmple(*bhi).all()) {
                    continue;
                }
                let tri = tris[r].v.map(|i| positions[i as usize]);
                if !tri.iter().any(|&x| ahead(x)) {
                    continue;
                }
                if !(two_sided(&tris[r]) || faces_source(r, (tri[0] + tri[1] + tri[2]) / 3.0)) {
                    continue;
                }
                let Some(line) = project(p, q, planes[r], caster, snap) else { continue };
                let Some(seg) = clip_to_triangle(&tri, planes[r], line[0], line[1], clip) else { continue };
                out.segments[r].push(seg);
                let (a, b) = ordered(line[0], line[1]);
                if emitter.is_none() && seen.insert(line_key(a, b, quantum), ()).is_none() {
                    if let Some([a, b]) = clip_to_box(a, b, bounds) {
                        out.lines.push(Discontinuity { a, b, normal: planes[r].n });
                    }
                }
            }
        }
    }
    out
}

/// The triangles on each edge of the welded input, by edge (its two vertex ids, lower first).
pub(super) fn edge_faces(tris: &[Tri]) -> HashMap<(u32, u32), Vec<u32>> {
    let mut edges: HashMap<(u32, u32), Vec<u32>> = HashMap::new();
    for (i, t) in tris.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (t.v[k], t.v[(k + 1) % 3]);
            edges.entry((a.min(b), a.max(b))).or_default().push(i as u32);
        }
    }
    edges
}

/// A segment's ends in a fixed order (lexicographic), whichever way it was found.
fn ordered(a: DVec3, b: DVec3) -> (DVec3, DVec3) {
    if a.to_array() <= b.to_array() {
        (a, b)
    } else {
        (b, a)
    }
}

/// A key that two copies of one line share (its ends in either order, quantised to `quantum`).
pub(super) fn line_key(a: DVec3, b: DVec3, quantum: f64) -> [i64; 6] {
    let (a, b) = ordered(a, b);
    let key = [a, b].map(|x| x.to_array().map(|c| (c / quantum).round() as i64));
    [key[0][0], key[0][1], key[0][2], key[1][0], key[1][1], key[1][2]]
}

/// The shadow of segment `pq` cast by `caster` onto `plane`: the projection of the part of `pq` in
/// front of the plane (between it and the source), or `None` if no part of it shadows the plane.
fn project(p: DVec3, q: DVec3, plane: Plane, caster: Caster, snap: f64) -> Option<[DVec3; 2]> {
    // Signed distances, with a point within `snap` of the plane on it: an edge standing on the
    // receiver (a block's vertical edge on the ground) throws its shadow from its foot exactly.
    let s = |x: DVec3| {
        let d = plane.n.dot(x) - plane.d;
        if d.abs() <= snap {
            0.0
        } else {
            d
        }
    };
    let (sp, sq) = (s(p), s(q));
    if sp == 0.0 && sq == 0.0 {
        // In the plane: the contact cuts deal with it.
        return None;
    }
    // The part of pq that can throw a shadow: in front of the plane (on the source's side), and for
    // a point light nearer the plane than the light (a point beyond the light's height casts away).
    // `side` is the sign of s on the lit side; `far` the most |s| that still casts.
    let (side, far) = match caster {
        Caster::Direction(d) => {
            let nd = plane.n.dot(d);
            if nd.abs() < 1e-9 {
                return None;
            }
            // Light travels along d; it reaches the plane from the side where s has the sign of −nd.
            (-nd.signum(), f64::INFINITY)
        }
        Caster::Point(l) | Caster::Corner(l, _) => {
            let sl = plane.n.dot(l) - plane.d;
            if sl.abs() <= snap {
                return None;
            }
            (sl.signum(), sl.abs() * (1.0 - 1e-6))
        }
    };
    let (hp, hq) = (side * sp, side * sq);
    // Clip to 0 ≤ h ≤ far (h is linear along pq); a point at h = 0 is its own shadow.
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    if hp < 0.0 && hq < 0.0 || hp > far && hq > far {
        return None;
    }
    if (hp < 0.0) != (hq < 0.0) {
        let t = hp / (hp - hq);
        if hp < 0.0 {
            t0 = t;
        } else {
            t1 = t;
        }
    }
    if (hp > far) != (hq > far) {
        let t = (hp - far) / (hp - hq);
        if hp > far {
            t0 = t0.max(t);
        } else {
            t1 = t1.min(t);
        }
    }
    if t1 - t0 <= 0.0 {
        return None;
    }
    let at = |t: f64| {
        if t == 0.0 {
            p
        } else if t == 1.0 {
            q
        } else {
            p + (q - p) * t
        }
    };
    let shadow = [at(t0), at(t1)].map(|x| {
        let h = s(x);
        if h == 0.0 {
            return x;
        }
        let w = match caster {
            Caster::Direction(d) => d,
            Caster::Point(l) | Caster::Corner(l, _) => x - l,
        };
        x - w * (h / plane.n.dot(w))
    });
    (shadow[0].distance(shadow[1]) > 16.0 * snap && shadow.iter().all(|x| x.is_finite())).then_some(shadow)
}

/// Segment `ab` clipped to the box `(lo, hi)` (slabs), if any of it is inside.
fn clip_to_box(a: DVec3, b: DVec3, (lo, hi): (DVec3, DVec3)) -> Option<[DVec3; 2]> {
    let d = b - a;
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for k in 0..3 {
        if d[k].abs() < f64::MIN_POSITIVE {
            if a[k] < lo[k] || a[k] > hi[k] {
                return None;
            }
            continue;
        }
        let (u, v) = ((lo[k] - a[k]) / d[k], (hi[k] - a[k]) / d[k]);
        t0 = t0.max(u.min(v));
        t1 = t1.min(u.max(v));
    }
    (t0 < t1).then(|| [a + d * t0, a + d * t1])
}

/// The discontinuity lines of a mesh, found by position (a uniform grid of line samples).
pub struct LineIndex<'a> {
    lines: &'a [Discontinuity],
    cell: f64,
    tol: f64,
    grid: HashMap<(i64, i64, i64), Vec<u32>>,
}

impl<'a> LineIndex<'a> {
    /// `extent` is the scene's bounding-box diagonal; a point within 1e-6 of it from a line is on it.
    pub fn new(lines: &'a [Discontinuity], extent: f64) -> Self {
        let cell = (extent / 256.0).max(f64::MIN_POSITIVE);
        let mut grid: HashMap<(i64, i64, i64), Vec<u32>> = HashMap::new();
        let key = |p: DVec3| ((p.x / cell).floor() as i64, (p.y / cell).floor() as i64, (p.z / cell).floor() as i64);
        for (i, l) in lines.iter().enumerate() {
            let steps = ((l.a.distance(l.b) / (0.5 * cell)).ceil() as usize).clamp(1, 1 << 16);
            let mut last = None;
            for k in 0..=steps {
                let c = key(l.a + (l.b - l.a) * (k as f64 / steps as f64));
                if last != Some(c) {
                    let cell = grid.entry(c).or_default();
                    if cell.last() != Some(&(i as u32)) {
                        cell.push(i as u32);
                    }
                    last = Some(c);
                }
            }
        }
        LineIndex { lines, cell, tol: 1e-6 * extent.max(f64::MIN_POSITIVE), grid }
    }

    /// Which side of each line through vertex `v` an element (centroid `c`, unit normal `n`) lies
    /// on, as bits (at most 32 lines): elements whose masks differ at `v` are not smoothed together
    /// there. A line counts at `v` if `v` lies on it (ends included: where two shadow lines meet at a
    /// shadow's corner, the shadowed quadrant is kept apart from the lit ones), and only for elements
    /// in its plane. At a line's end inside a lit or a shadowed region this splits one vertex's
    /// corners where light is continuous; their estimates then agree anyway.
    pub fn side_mask(&self, v: DVec3, c: DVec3, n: DVec3) -> u32 {
        if self.lines.is_empty() {
            return 0;
        }
        let k = ((v.x / self.cell).floor() as i64, (v.y / self.cell).floor() as i64, (v.z / self.cell).floor() as i64);
        let mut mask = 0u32;
        let mut bit = 0;
        let mut done: Vec<u32> = Vec::new();
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(ids) = self.grid.get(&(k.0 + dx, k.1 + dy, k.2 + dz)) else { continue };
                    for &i in ids {
                        if bit >= 32 || done.contains(&i) {
                            continue;
                        }
                        done.push(i);
                        let l = &self.lines[i as usize];
                        let axis = l.b - l.a;
                        let len = axis.length();
                        let t = (v - l.a).dot(axis) / len;
                        if t < -self.tol || t > len + self.tol || (v - l.a - axis * (t / len)).length() > self.tol {
                            continue;
                        }
                        if n.dot(l.normal).abs() < 1.0 - 1e-9 {
                            continue;
                        }
                        if (c - v).dot(l.normal.cross(axis)) > 0.0 {
                            mask |= 1 << bit;
                        }
                        bit += 1;
                    }
                }
            }
        }
        mask
    }
}
