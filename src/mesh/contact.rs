//! Meshing to contacts: where one surface touches or passes through another, the mesh gets an edge.
//!
//! Radiosity is discontinuous in value (a D⁰ discontinuity, Heckbert 1992; Baum, Rushmeier &
//! Winget 1989 meshed to such intersections) where surfaces meet: the floor under a block receives
//! nothing, the floor beside it is lit. An element that straddles the contact line averages the two
//! — its visible part is too dark, it shoots too little to the block's side, and Gouraud shading
//! smears the contact shadow. Cutting the input triangles along every intersection segment first
//! lets the uniform refinement that follows put element edges exactly on the contact.
//!
//! For every pair of non-coplanar triangles whose bounding boxes meet, the part of each one's
//! plane that the other crosses (its edge lying on the plane, for a block standing on a floor) is
//! clipped to the triangle. Each cut triangle, together with its edge-neighbours in the same plane
//! and with the same attributes (a "region", so the input's own diagonals leave no slivers), is
//! re-triangulated by a constrained Delaunay triangulation (the `spade` crate) of the region's
//! outline, the segments' ends and their crossings, with the outline and the segments as
//! constraints. A segment end on an input edge is shared, by parameter along that edge, with the
//! triangle on the other side, which is re-triangulated with it too: the result has no T-vertices
//! (the refinement that follows needs a conforming mesh).
//!
//! Slivers of the input (a triangle [`SLIVER_ASPECT`] times longer than high, as CAD exports leave
//! them around a stray vertex) seed regions the same way, with no segment: the constrained
//! Delaunay triangulation of the region's outline leaves out the vertices inside it, so the stray
//! vertex and its slivers go. Bisection cannot mend a sliver (its children are as thin), and a
//! sliver's elements, thin and short of hemicube pixels, come out noisy and pull the smoothed
//! vertex values along them off.

use super::cover::cover_cuts;
use super::refine::Tri;
use super::shadow::{shadow_cuts, Caster, Discontinuity, ShadowCuts};
use glam::DVec3;
use spade::handles::FixedVertexHandle;
use spade::{ConstrainedDelaunayTriangulation, HasPosition, Point2, Triangulation};
use std::collections::HashMap;

/// Points within this fraction of the scene's extent of a plane, a line or a point count as on it.
const SNAP: f64 = 1e-7;

/// A triangle whose bounding box spans more grid cells than this is paired with every triangle
/// instead of being entered in the grid (a floor under many small objects).
const MAX_CELLS_PER_TRIANGLE: usize = 4096;

/// A triangle whose longest edge is more than this many times its height over that edge is a
/// sliver. Triangles of ordinary meshes (a right isosceles one: 2; half a 10:1 strip: 10) stay well
/// below it.
pub const SLIVER_ASPECT: f64 = 100.0;

/// Whether a triangle with corners `p` is a sliver ([`SLIVER_ASPECT`]).
fn is_sliver(p: [DVec3; 3]) -> bool {
    let area2 = (p[1] - p[0]).cross(p[2] - p[0]).length();
    let longest2 = p[0].distance_squared(p[1]).max(p[1].distance_squared(p[2])).max(p[2].distance_squared(p[0]));
    // Longest edge over its height: L / (2A / L) = L² / 2A.
    longest2 > SLIVER_ASPECT * area2
}

/// Counts for reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ContactStats {
    /// Input triangles cut along a contact.
    pub cut: usize,
    /// Slivers re-triangulated with their region (no contact).
    pub slivers: usize,
    /// Input triangles re-triangulated only to share a neighbour's new edge point.
    pub stitched: usize,
    /// Triangles out, in place of the `cut + stitched` in.
    pub pieces: usize,
    /// Shadow lines of suns and point lights cut along ([`super::shadow`]).
    pub shadow_lines: usize,
    /// Lights whose shadows were too costly to find (see [`super::shadow::MAX_TESTS`]).
    pub shadows_skipped: usize,
    /// Cover outlines cut along ([`super::cover`]).
    pub cover_lines: usize,
    /// Whether covers were too costly to find (parallel surfaces of too many triangles).
    pub covers_skipped: bool,
    /// Regions re-triangulated without their shadow lines, which could not be triangulated there
    /// ([`CutRules::robust`]).
    pub shadows_unmeshed: usize,
}

/// Which cuts [`conform`] makes beyond the contacts and shadow lines, and how (by meshing version:
/// [`crate::settings::Settings::meshing`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CutRules {
    /// Cut along the outlines of covers too ([`super::cover`]).
    pub covers: bool,
    /// A segment just outside a triangle's edge is dropped rather than kept whole (a shadow line
    /// projected far past the triangle used to leave mesh positions kilometres off the scene);
    /// and a region whose shadow lines cannot be triangulated (degenerate input) is
    /// re-triangulated without them, where before the whole scene lost its shadow lines.
    pub robust: bool,
}

/// How segments are clipped to triangles: points within `snap` (m) of a line count as on it, and
/// [`CutRules::robust`]'s rule.
#[derive(Clone, Copy, Debug)]
pub(super) struct Clip {
    pub snap: f64,
    pub strict: bool,
}

/// A triangle's plane: `n · x = d`, `n` unit.
#[derive(Clone, Copy)]
pub(super) struct Plane {
    pub n: DVec3,
    pub d: f64,
}

/// New points on input edges, by edge, with their parameter from the edge's lower vertex id.
#[derive(Default)]
struct EdgePoints {
    by_edge: HashMap<(u32, u32), Vec<(f64, u32)>>,
}

impl EdgePoints {
    /// The id of the point at parameter `t` of edge `(a, b)` (from `a`), reusing a point or an
    /// endpoint within `snap` of it.
    fn point(&mut self, positions: &mut Vec<DVec3>, a: u32, b: u32, t: f64, snap: f64) -> u32 {
        let (lo, hi) = (a.min(b), a.max(b));
        let t = if a == lo { t } else { 1.0 - t };
        let (pl, ph) = (positions[lo as usize], positions[hi as usize]);
        let len = pl.distance(ph);
        if t * len <= snap {
            return lo;
        }
        if (1.0 - t) * len <= snap {
            return hi;
        }
        let list = self.by_edge.entry((lo, hi)).or_default();
        if let Some(&(_, id)) = list.iter().find(|(s, _)| (s - t).abs() * len <= snap) {
            return id;
        }
        positions.push(pl + (ph - pl) * t);
        let id = (positions.len() - 1) as u32;
        list.push((t, id));
        id
    }

    /// The points strictly inside edge `(a, b)`, ordered from `a` to `b`.
    fn between(&self, a: u32, b: u32) -> Vec<u32> {
        let Some(list) = self.by_edge.get(&(a.min(b), a.max(b))) else { return Vec::new() };
        let mut pts: Vec<(f64, u32)> = list.iter().map(|&(t, id)| (if a < b { t } else { 1.0 - t }, id)).collect();
        pts.sort_by(|x, y| x.0.total_cmp(&y.0));
        pts.into_iter().map(|p| p.1).collect()
    }
}

/// A segment end: a vertex already in the mesh (a corner or a shared edge point), or a point
/// inside the triangle.
#[derive(Clone, Copy, Debug)]
enum End {
    Vertex(u32),
    Inside(DVec3),
}

/// A vertex of one triangle's constrained Delaunay triangulation, in the triangle's plane frame.
#[derive(Clone, Copy, Debug)]
struct Site {
    p: Point2<f64>,
    /// Mesh vertex id.
    id: u32,
}

impl HasPosition for Site {
    type Scalar = f64;
    fn position(&self) -> Point2<f64> {
        self.p
    }
}

/// Cuts `tris` along their mutual intersections (see the module docs), along the hard shadows
/// of `casters` ([`super::shadow`]) and, if `covers`, along the outlines of covers
/// ([`super::cover`]); `two_sided` says which triangles radiate from both sides. New vertices are appended
/// to `positions`. Gives up (`None`; `positions` may have grown) if more than `limit` triangles
/// would come out or a triangulation fails.
pub fn conform(
    positions: &mut Vec<DVec3>,
    tris: &[Tri],
    extent: f64,
    limit: usize,
    casters: &[Caster],
    rules: CutRules,
    two_sided: &dyn Fn(&Tri) -> bool,
) -> Option<(Vec<Tri>, ContactStats, Vec<Discontinuity>)> {
    let clip = Clip { snap: SNAP * extent.max(f64::MIN_POSITIVE), strict: rules.robust };
    let snap = clip.snap;
    let planes: Vec<Plane> = tris
        .iter()
        .map(|t| {
            let p = t.v.map(|i| positions[i as usize]);
            let n = (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero();
            Plane { n, d: n.dot(p[0]) }
        })
        .collect();
    let shadows = shadow_cuts(positions, tris, &planes, casters, two_sided, extent, clip);
    let mut cuts = shadows.segments;
    // Each triangle's shadow segments come first in its cuts.
    let shadow_count: Vec<usize> = cuts.iter().map(Vec::len).collect();
    let mut lines = shadows.lines;
    let covered = if rules.covers {
        cover_cuts(positions, tris, &planes, two_sided, extent, clip)
    } else {
        ShadowCuts::default()
    };
    for (cut, more) in cuts.iter_mut().zip(covered.segments) {
        cut.extend(more);
    }
    lines.extend(covered.lines.iter().copied());
    for (a, b) in candidate_pairs(positions, tris, snap) {
        let (ta, tb) = (&tris[a], &tris[b]);
        let shared = ta.v.iter().filter(|v| tb.v.contains(v)).count();
        if shared >= 2 || planes[a].n.dot(planes[b].n).abs() > 1.0 - 1e-12 {
            continue;
        }
        let pa = ta.v.map(|i| positions[i as usize]);
        let pb = tb.v.map(|i| positions[i as usize]);
        if let Some(s) = cut_of(&pa, planes[a], &pb, clip) {
            cuts[a].push(s);
        }
        if let Some(s) = cut_of(&pb, planes[b], &pa, clip) {
            cuts[b].push(s);
        }
    }
    let seeds: Vec<bool> =
        cuts.iter().zip(tris).map(|(c, t)| !c.is_empty() || is_sliver(t.v.map(|i| positions[i as usize]))).collect();
    if !seeds.contains(&true) {
        let stats = ContactStats { covers_skipped: covered.skipped > 0, ..ContactStats::default() };
        return Some((tris.to_vec(), stats, lines));
    }

    // Segment ends on an input edge become shared edge points first, so that both triangles of
    // the edge see them.
    let mut edge_points = EdgePoints::default();
    let segments: Vec<Vec<[End; 2]>> = cuts
        .iter()
        .zip(tris)
        .map(|(cuts, t)| {
            cuts.iter().map(|seg| seg.map(|x| classify(x, t, positions, &mut edge_points, snap))).collect()
        })
        .collect();

    let region = regions(positions, tris, &planes, &seeds, snap);
    let mut stats = ContactStats {
        shadow_lines: lines.len() - covered.lines.len(),
        shadows_skipped: shadows.skipped,
        cover_lines: covered.lines.len(),
        covers_skipped: covered.skipped > 0,
        ..ContactStats::default()
    };
    let mut out = Vec::with_capacity(tris.len() + 16 * cuts.iter().filter(|c| !c.is_empty()).count());
    let regions_count = region.iter().filter(|&&r| r != NO_REGION).map(|&r| r as usize + 1).max().unwrap_or(0);
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); regions_count];
    for (i, &r) in region.iter().enumerate() {
        if r != NO_REGION {
            members[r as usize].push(i);
        }
    }
    let mut done = vec![false; tris.len()];
    for (k, t) in tris.iter().enumerate() {
        if done[k] {
            continue;
        }
        let group = match region[k] {
            // Most triangles: untouched by any cut, with no shared point on their edges.
            NO_REGION if (0..3).all(|i| edge_points.between(t.v[i], t.v[(i + 1) % 3]).is_empty()) => {
                out.push(*t);
                continue;
            }
            NO_REGION => vec![k],
            r => std::mem::take(&mut members[r as usize]),
        };
        for &i in &group {
            done[i] = true;
        }
        let boundary = region_boundary(tris, &group, &edge_points);
        // A region holds a cut triangle; a lone triangle gets here for a shared point on its edges.
        let cut = group.iter().any(|&i| !segments[i].is_empty());
        if cut {
            stats.cut += group.iter().filter(|&&i| !segments[i].is_empty()).count();
        } else if group.iter().any(|&i| seeds[i]) {
            stats.slivers += group.iter().filter(|&&i| seeds[i]).count();
        } else {
            stats.stitched += 1;
        }
        let before = (out.len(), positions.len());
        let segs: Vec<[End; 2]> = group.iter().flat_map(|&i| segments[i].iter().copied()).collect();
        let attempt = |segs: &[[End; 2]], positions: &mut Vec<DVec3>, out: &mut Vec<Tri>| {
            // The triangulation crate asserts its own invariants; one failing on a region's
            // degenerate input fails that region only.
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                retriangulate(tris, &group, planes[k].n, &boundary, segs, snap, positions, out)
            }))
            .ok()
            .flatten()
        };
        let done = if !rules.robust {
            retriangulate(tris, &group, planes[k].n, &boundary, &segs, snap, positions, &mut out)
        } else if attempt(&segs, positions, &mut out).is_some() {
            Some(())
        } else if group.iter().any(|&i| shadow_count[i] > 0) {
            // Without its shadow lines (their ends on the region's edges stay, so its neighbours
            // still conform): the rest of the scene keeps its own.
            out.truncate(before.0);
            positions.truncate(before.1);
            stats.shadows_unmeshed += 1;
            let other: Vec<[End; 2]> =
                group.iter().flat_map(|&i| segments[i][shadow_count[i]..].iter().copied()).collect();
            attempt(&other, positions, &mut out)
        } else {
            None
        };
        done?;
        stats.pieces += out.len() - before.0;
        if out.len() > limit {
            return None;
        }
    }
    Some((out, stats, lines))
}

/// Most input triangles re-triangulated together around a contact.
const MAX_REGION: usize = 256;

const NO_REGION: u32 = u32::MAX;

/// Groups each seed (a cut triangle or a sliver) with its edge-neighbours in the same plane, of
/// the same surface and with the same affine attributes (texture coordinates, authored normals), up
/// to [`MAX_REGION`] triangles: they are re-triangulated as one polygon, so a cut near a shared
/// edge does not leave a sliver along it (as it would if each triangle were re-triangulated alone).
fn regions(positions: &[DVec3], tris: &[Tri], planes: &[Plane], seeds: &[bool], snap: f64) -> Vec<u32> {
    let mut by_edge: HashMap<(u32, u32), Vec<u32>> = HashMap::new();
    for (k, t) in tris.iter().enumerate() {
        for i in 0..3 {
            let (a, b) = (t.v[i], t.v[(i + 1) % 3]);
            by_edge.entry((a.min(b), a.max(b))).or_default().push(k as u32);
        }
    }
    let mut region = vec![NO_REGION; tris.len()];
    let mut next = 0u32;
    for seed in 0..tris.len() {
        if !seeds[seed] || region[seed] != NO_REGION {
            continue;
        }
        region[seed] = next;
        let mut queue = vec![seed];
        let mut count = 1;
        while let Some(k) = queue.pop() {
            let t = &tris[k];
            for i in 0..3 {
                let (a, b) = (t.v[i], t.v[(i + 1) % 3]);
                let Some(&[x, y]) = by_edge.get(&(a.min(b), a.max(b))).map(Vec::as_slice) else { continue };
                let other = if x as usize == k { y } else { x } as usize;
                if count >= MAX_REGION
                    || region[other] != NO_REGION
                    || !mergeable(positions, tris, planes, k, other, snap)
                {
                    continue;
                }
                region[other] = next;
                count += 1;
                queue.push(other);
            }
        }
        next += 1;
    }
    region
}

/// Whether edge-neighbours `a` and `b` are one planar piece of one surface with one affine map
/// of corner attributes (so re-triangulating across their shared edge changes nothing but the
/// triangles).
fn mergeable(positions: &[DVec3], tris: &[Tri], planes: &[Plane], a: usize, b: usize, snap: f64) -> bool {
    let (ta, tb) = (&tris[a], &tris[b]);
    if ta.surface != tb.surface
        || planes[a].n.dot(planes[b].n) < 1.0 - 1e-12
        || (planes[a].d - planes[b].d).abs() > snap
    {
        return false;
    }
    // `a`'s attributes, extended affinely, must give `b`'s at each of `b`'s corners.
    let corner = ta.v.map(|i| positions[i as usize]);
    let close = |x: glam::Vec3, y: glam::Vec3| (x - y).abs().max_element() <= 1e-5 * (1.0 + x.abs().max_element());
    (0..3).all(|k| {
        let w = barycentric(&corner, planes[a].n, positions[tb.v[k] as usize]).map(|x| x as f32);
        let at = |f: &dyn Fn(usize) -> glam::Vec3| f(0) * w[0] + f(1) * w[1] + f(2) * w[2];
        let uv = |s: usize| move |i: usize| ta.uv[s][i].extend(0.0);
        close(at(&|i| ta.n[i]), tb.n[k])
            && close(at(&uv(0)), tb.uv[0][k].extend(0.0))
            && close(at(&uv(1)), tb.uv[1][k].extend(0.0))
    })
}

/// The boundary of a group of triangles as chains of vertex ids, one per boundary edge (its start,
/// then the shared edge points along it; the end is the next chain's start).
fn region_boundary(tris: &[Tri], group: &[usize], edge_points: &EdgePoints) -> Vec<Vec<u32>> {
    let mut inner: HashMap<(u32, u32), u32> = HashMap::new();
    for &k in group {
        let t = &tris[k];
        for i in 0..3 {
            let (a, b) = (t.v[i], t.v[(i + 1) % 3]);
            *inner.entry((a.min(b), a.max(b))).or_default() += 1;
        }
    }
    let mut chains = Vec::new();
    for &k in group {
        let t = &tris[k];
        for i in 0..3 {
            let (a, b) = (t.v[i], t.v[(i + 1) % 3]);
            if inner[&(a.min(b), a.max(b))] == 1 {
                chains.push(std::iter::once(a).chain(edge_points.between(a, b)).chain(std::iter::once(b)).collect());
            }
        }
    }
    chains
}

/// Where a segment end `x` (in triangle `t`'s plane, inside or on it) lies: on a corner, on an
/// edge (registered as a shared point), or inside.
fn classify(x: DVec3, t: &Tri, positions: &mut Vec<DVec3>, edge_points: &mut EdgePoints, snap: f64) -> End {
    let p = t.v.map(|i| positions[i as usize]);
    if let Some(i) = (0..3).find(|&i| p[i].distance(x) <= snap) {
        return End::Vertex(t.v[i]);
    }
    for i in 0..3 {
        let (a, b) = (p[i], p[(i + 1) % 3]);
        let d = b - a;
        let s = (x - a).dot(d) / d.length_squared();
        if (0.0..=1.0).contains(&s) && (a + d * s).distance(x) <= snap {
            return End::Vertex(edge_points.point(positions, t.v[i], t.v[(i + 1) % 3], s, snap));
        }
    }
    End::Inside(x)
}

#[allow(clippy::too_many_arguments)]
/// Replaces the triangles `group` (one plane, unit normal `n`) by the constrained Delaunay
/// triangulation of their outer edges (`boundary` chains, shared edge points included) and the
/// `segments`, pushing the triangles that lie inside the group onto `out`, each with the corner
/// attributes of the input triangle it lies in, interpolated. New vertices (segment ends inside
/// the group, crossings) are appended to `positions`. `None` if the constraints cannot all be
/// added (the input is then left uncut).
fn retriangulate(
    tris: &[Tri],
    group: &[usize],
    n: DVec3,
    boundary: &[Vec<u32>],
    segments: &[[End; 2]],
    snap: f64,
    positions: &mut Vec<DVec3>,
    out: &mut Vec<Tri>,
) -> Option<()> {
    let first = tris[group[0]].v.map(|i| positions[i as usize]);
    let mut cdt = Cdt::new(Frame::new(&first, n));
    for chain in boundary {
        cdt.constrain(chain, positions)?;
    }
    let ends = segment_ends(segments, positions);
    let mut splits = crossings(&ends, &cdt.frame, positions);
    add_ends_inside(&ends, &mut splits, snap);
    for chain in split_chains(&ends, splits) {
        cdt.constrain(&chain, positions)?;
    }
    push_inner_faces(&cdt, tris, group, n, positions, out);
    Some(())
}

/// A region's plane as 2D coordinates: origin at the first corner of its first triangle, `ex`
/// along that triangle's first edge, `ey = n × ex` (counter-clockwise about `n` stays so).
struct Frame {
    origin: DVec3,
    ex: DVec3,
    ey: DVec3,
}

impl Frame {
    fn new(first: &[DVec3; 3], n: DVec3) -> Self {
        let ex = (first[1] - first[0]).normalize_or_zero();
        Frame { origin: first[0], ex, ey: n.cross(ex) }
    }

    /// `q` (in the plane) in the frame's coordinates, metres.
    fn to_2d(&self, q: DVec3) -> Point2<f64> {
        let d = q - self.origin;
        Point2::new(d.dot(self.ex), d.dot(self.ey))
    }
}

/// A constrained Delaunay triangulation of one region in progress, each mesh vertex in it once.
struct Cdt {
    frame: Frame,
    cdt: ConstrainedDelaunayTriangulation<Site>,
    handles: HashMap<u32, FixedVertexHandle>,
}

impl Cdt {
    fn new(frame: Frame) -> Self {
        Cdt { frame, cdt: ConstrainedDelaunayTriangulation::new(), handles: HashMap::new() }
    }

    /// The triangulation's vertex for mesh vertex `id` at `x`, inserted on first use; `None` if
    /// spade refuses the point (a coordinate that is NaN, or too large or too small for it).
    fn vertex(&mut self, id: u32, x: DVec3) -> Option<FixedVertexHandle> {
        if let Some(&h) = self.handles.get(&id) {
            return Some(h);
        }
        let h = self.cdt.insert(Site { p: self.frame.to_2d(x), id }).ok()?;
        self.handles.insert(id, h);
        Some(h)
    }

    /// Inserts the vertices of `chain` and constrains the edge between each consecutive two (two
    /// that landed on one triangulation vertex need none). `None` if a constraint cannot be added
    /// as given (it would cross one already there: rounding on a degenerate input).
    fn constrain(&mut self, chain: &[u32], positions: &[DVec3]) -> Option<()> {
        let hs: Vec<_> = chain.iter().map(|&id| self.vertex(id, positions[id as usize])).collect::<Option<_>>()?;
        for w in hs.windows(2) {
            if w[0] != w[1]
                && !self.cdt.exists_constraint(w[0], w[1])
                && self.cdt.try_add_constraint(w[0], w[1]).is_empty()
            {
                return None;
            }
        }
        Some(())
    }
}

/// Each segment's two ends as mesh vertices (id, position); an end inside the group becomes a new
/// vertex, appended to `positions`.
fn segment_ends(segments: &[[End; 2]], positions: &mut Vec<DVec3>) -> Vec<[(u32, DVec3); 2]> {
    segments
        .iter()
        .map(|seg| {
            seg.map(|end| match end {
                End::Vertex(id) => (id, positions[id as usize]),
                End::Inside(x) => {
                    positions.push(x);
                    ((positions.len() - 1) as u32, x)
                }
            })
        })
        .collect()
}

/// Where segments cross: for each segment, (parameter along it, vertex) of every point strictly
/// inside both it and another segment that shares no end with it and is not parallel to it. Each
/// crossing is one new vertex, appended to `positions` and listed for both segments.
fn crossings(ends: &[[(u32, DVec3); 2]], frame: &Frame, positions: &mut Vec<DVec3>) -> Vec<Vec<(f64, u32)>> {
    let v2 = |x: DVec3| {
        let p = frame.to_2d(x);
        glam::DVec2::new(p.x, p.y)
    };
    let mut crossings: Vec<Vec<(f64, u32)>> = vec![Vec::new(); ends.len()];
    for i in 0..ends.len() {
        for j in i + 1..ends.len() {
            let ([a, b], [c, d]) = (ends[i], ends[j]);
            let shared = [a.0, b.0].iter().any(|v| *v == c.0 || *v == d.0);
            let (p, q, r, t) = (v2(a.1), v2(b.1), v2(c.1), v2(d.1));
            let (e, f) = (q - p, t - r);
            let denom = e.perp_dot(f);
            if shared || denom.abs() <= 1e-12 * e.length() * f.length() {
                continue;
            }
            let g = r - p;
            let (u, w) = (g.perp_dot(f) / denom, g.perp_dot(e) / denom);
            let inside = |x: f64| x > 1e-9 && x < 1.0 - 1e-9;
            if inside(u) && inside(w) {
                positions.push(a.1 + (b.1 - a.1) * u);
                let id = (positions.len() - 1) as u32;
                crossings[i].push((u, id));
                crossings[j].push((w, id));
            }
        }
    }
    crossings
}

/// Adds to each segment's `splits` the ends of other segments that lie strictly inside it (within
/// `snap`) and are not already there, so that segments meeting in a T share the vertex.
fn add_ends_inside(ends: &[[(u32, DVec3); 2]], splits: &mut [Vec<(f64, u32)>], snap: f64) {
    for i in 0..ends.len() {
        let [a, b] = ends[i];
        let (p, q) = (a.1, b.1);
        let dir = q - p;
        for (j, other) in ends.iter().enumerate() {
            for &(id, x) in other {
                if j == i || id == a.0 || id == b.0 {
                    continue;
                }
                let u = (x - p).dot(dir) / dir.length_squared();
                if u > 1e-9
                    && u < 1.0 - 1e-9
                    && (p + dir * u).distance(x) <= snap
                    && !splits[i].iter().any(|c| c.1 == id)
                {
                    splits[i].push((u, id));
                }
            }
        }
    }
}

/// Each segment as a chain of vertex ids: its start, its split points in order along it, its end.
/// Constrained link by link, the segments then touch only at chain vertices.
fn split_chains(ends: &[[(u32, DVec3); 2]], mut splits: Vec<Vec<(f64, u32)>>) -> Vec<Vec<u32>> {
    ends.iter()
        .zip(&mut splits)
        .map(|(seg, cuts)| {
            cuts.sort_by(|x, y| x.0.total_cmp(&y.0));
            std::iter::once(seg[0].0).chain(cuts.iter().map(|c| c.1)).chain(std::iter::once(seg[1].0)).collect()
        })
        .collect()
}

/// Pushes onto `out` every face of `cdt` that lies in one of the `group`'s input triangles (the
/// one holding its centroid), with that triangle's corner attributes interpolated. Faces outside
/// the group (the hull of a non-convex group, a hole), slivers of rounding (an edge point a hair
/// outside its edge) and flipped faces are left out.
fn push_inner_faces(cdt: &Cdt, tris: &[Tri], group: &[usize], n: DVec3, positions: &[DVec3], out: &mut Vec<Tri>) {
    let ids: Vec<u32> = cdt.cdt.vertices().map(|v| v.data().id).collect();
    let corners: Vec<[DVec3; 3]> = group.iter().map(|&k| tris[k].v.map(|i| positions[i as usize])).collect();
    for f in cdt.cdt.inner_faces() {
        let v = f.vertices().map(|h| ids[h.fix().index()]);
        let q = v.map(|i| positions[i as usize]);
        let area2 = (q[1] - q[0]).cross(q[2] - q[0]).dot(n);
        let longest2 = q[0].distance_squared(q[1]).max(q[1].distance_squared(q[2])).max(q[2].distance_squared(q[0]));
        if area2.is_nan() || area2 <= 2e-12 * longest2 {
            continue;
        }
        let c = (q[0] + q[1] + q[2]) / 3.0;
        let Some(src) = corners.iter().position(|tri| barycentric(tri, n, c).iter().all(|&b| b >= -1e-9)) else {
            continue;
        };
        out.push(interpolated(&tris[group[src]], &corners[src], n, v, q));
    }
}

/// The triangle with vertices `v` (at `q`, inside input triangle `t` with corners `corner`, plane
/// normal `n`), its normals and texture coordinates interpolated from `t`'s corners.
fn interpolated(t: &Tri, corner: &[DVec3; 3], n: DVec3, v: [u32; 3], q: [DVec3; 3]) -> Tri {
    let w = q.map(|x| barycentric(corner, n, x));
    let normal = w.map(|b| (t.n[0] * b[0] as f32 + t.n[1] * b[1] as f32 + t.n[2] * b[2] as f32).normalize_or_zero());
    let uv = [0, 1].map(|s| w.map(|b| t.uv[s][0] * b[0] as f32 + t.uv[s][1] * b[1] as f32 + t.uv[s][2] * b[2] as f32));
    Tri::new(v, normal, t.surface, uv)
}

/// Barycentric coordinates of `x` (in the plane of `tri`, normal `n`) with respect to `tri`.
fn barycentric(tri: &[DVec3; 3], n: DVec3, x: DVec3) -> [f64; 3] {
    let area = (tri[1] - tri[0]).cross(tri[2] - tri[0]).dot(n);
    if area.abs() <= f64::MIN_POSITIVE {
        return [1.0 / 3.0; 3];
    }
    let b0 = (tri[1] - x).cross(tri[2] - x).dot(n) / area;
    let b1 = (tri[2] - x).cross(tri[0] - x).dot(n) / area;
    [b0, b1, 1.0 - b0 - b1]
}

/// Pairs `(a, b)`, `a < b`, of triangles whose bounding boxes (grown by `snap`) may meet.
fn candidate_pairs(positions: &[DVec3], tris: &[Tri], snap: f64) -> Vec<(usize, usize)> {
    let boxes: Vec<(DVec3, DVec3)> = tris
        .iter()
        .map(|t| {
            let p = t.v.map(|i| positions[i as usize]);
            (p[0].min(p[1]).min(p[2]) - DVec3::splat(snap), p[0].max(p[1]).max(p[2]) + DVec3::splat(snap))
        })
        .collect();
    let overlap = |a: usize, b: usize| {
        let (x, y) = (boxes[a], boxes[b]);
        x.0.cmple(y.1).all() && y.0.cmple(x.1).all()
    };
    let size: f64 = boxes.iter().map(|(lo, hi)| (*hi - *lo).max_element()).sum();
    let cell = (2.0 * size / tris.len().max(1) as f64).max(snap * 16.0);
    let key = |p: DVec3| ((p.x / cell).floor() as i64, (p.y / cell).floor() as i64, (p.z / cell).floor() as i64);
    let mut grid: HashMap<(i64, i64, i64), Vec<u32>> = HashMap::new();
    let mut big = Vec::new();
    for (i, (lo, hi)) in boxes.iter().enumerate() {
        let (a, b) = (key(*lo), key(*hi));
        let cells = ((b.0 - a.0 + 1) as f64) * ((b.1 - a.1 + 1) as f64) * ((b.2 - a.2 + 1) as f64);
        if cells.is_nan() || cells > MAX_CELLS_PER_TRIANGLE as f64 {
            big.push(i);
            continue;
        }
        for x in a.0..=b.0 {
            for y in a.1..=b.1 {
                for z in a.2..=b.2 {
                    grid.entry((x, y, z)).or_default().push(i as u32);
                }
            }
        }
    }
    let mut pairs = Vec::new();
    for members in grid.values() {
        for (n, &a) in members.iter().enumerate() {
            for &b in &members[n + 1..] {
                if overlap(a as usize, b as usize) {
                    pairs.push((a.min(b) as usize, a.max(b) as usize));
                }
            }
        }
    }
    for &a in &big {
        for b in 0..tris.len() {
            if a != b && overlap(a, b) {
                pairs.push((a.min(b), a.max(b)));
            }
        }
    }
    pairs.sort_unstable();
    pairs.dedup();
    pairs
}

/// The segment where triangle `other` meets the plane of triangle `tri` (`plane`), clipped to
/// `tri`; `None` unless it has length and runs through `tri`'s inside (not along its boundary).
fn cut_of(tri: &[DVec3; 3], plane: Plane, other: &[DVec3; 3], clip: Clip) -> Option<[DVec3; 2]> {
    let snap = clip.snap;
    let s = other.map(|p| {
        let d = plane.n.dot(p) - plane.d;
        if d.abs() <= snap {
            0.0
        } else {
            d
        }
    });
    if s.iter().all(|&d| d > 0.0) || s.iter().all(|&d| d < 0.0) || s.iter().all(|&d| d == 0.0) {
        return None;
    }
    let mut pts: Vec<DVec3> = Vec::with_capacity(3);
    for i in 0..3 {
        let j = (i + 1) % 3;
        if s[i] == 0.0 {
            pts.push(other[i]);
        }
        if s[i] * s[j] < 0.0 {
            pts.push(other[i] + (other[j] - other[i]) * (s[i] / (s[i] - s[j])));
        }
    }
    let (a, b) = match pts[..] {
        [a, b] => (a, b),
        _ => return None,
    };
    clip_to_triangle(tri, plane, a, b, clip)
}

/// Segment `ab`, moved onto `tri`'s plane, clipped to `tri`; `None` unless it has length and runs
/// through the triangle's inside (not along its boundary).
pub(super) fn clip_to_triangle(
    tri: &[DVec3; 3],
    plane: Plane,
    mut a: DVec3,
    mut b: DVec3,
    clip: Clip,
) -> Option<[DVec3; 2]> {
    let snap = clip.snap;
    // Both ends outside one edge: the segment misses the triangle. Without `strict`, ends
    // outside by less than `snap` counted as neither out nor in, and such a segment was kept
    // whole however far it ran.
    let outside = if clip.strict { 0.0 } else { -snap };
    // Onto the plane exactly, then clipped to the triangle's three inner half-planes.
    a -= plane.n * (plane.n.dot(a) - plane.d);
    b -= plane.n * (plane.n.dot(b) - plane.d);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    let mut along = [false; 3];
    for i in 0..3 {
        let (p, q) = (tri[i], tri[(i + 1) % 3]);
        let inward = plane.n.cross(q - p).normalize_or_zero();
        let (da, db) = (inward.dot(a - p), inward.dot(b - p));
        if da.abs() <= snap && db.abs() <= snap {
            along[i] = true;
            continue;
        }
        if da < outside && db < outside {
            return None;
        }
        if (da < 0.0) != (db < 0.0) {
            let t = da / (da - db);
            if da < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    let len = a.distance(b);
    if along.iter().any(|&x| x) || (t1 - t0) * len <= 16.0 * snap {
        return None;
    }
    Some([a + (b - a) * t0, a + (b - a) * t1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{Vec2, Vec3};

    fn tri(v: [u32; 3], surface: u32, positions: &[DVec3]) -> Tri {
        // Texture coordinates that are a linear function of position, so interpolation is checkable.
        let uv = v.map(|i| {
            let p = positions[i as usize];
            Vec2::new((p.x + 2.0 * p.y) as f32, (p.z - p.y) as f32)
        });
        Tri::new(v, [Vec3::Y; 3], surface, [uv, uv])
    }

    fn quad(positions: &mut Vec<DVec3>, corners: [DVec3; 4], surface: u32, out: &mut Vec<Tri>) {
        let base = positions.len() as u32;
        positions.extend(corners);
        out.push(tri([base, base + 1, base + 2], surface, positions));
        out.push(tri([base, base + 2, base + 3], surface, positions));
    }

    /// A unit floor (y = 0, facing up) and an open box standing on it (four sides and a top).
    fn floor_and_box(lo: [f64; 2], hi: [f64; 2], height: f64) -> (Vec<DVec3>, Vec<Tri>) {
        let mut p = Vec::new();
        let mut t = Vec::new();
        let d = |x: f64, y: f64, z: f64| DVec3::new(x, y, z);
        quad(&mut p, [d(0.0, 0.0, 0.0), d(0.0, 0.0, 1.0), d(1.0, 0.0, 1.0), d(1.0, 0.0, 0.0)], 0, &mut t);
        let ([x0, z0], [x1, z1], h) = (lo, hi, height);
        quad(&mut p, [d(x0, 0.0, z0), d(x1, 0.0, z0), d(x1, h, z0), d(x0, h, z0)], 1, &mut t);
        quad(&mut p, [d(x1, 0.0, z0), d(x1, 0.0, z1), d(x1, h, z1), d(x1, h, z0)], 1, &mut t);
        quad(&mut p, [d(x1, 0.0, z1), d(x0, 0.0, z1), d(x0, h, z1), d(x1, h, z1)], 1, &mut t);
        quad(&mut p, [d(x0, 0.0, z1), d(x0, 0.0, z0), d(x0, h, z0), d(x0, h, z1)], 1, &mut t);
        quad(&mut p, [d(x0, h, z0), d(x1, h, z0), d(x1, h, z1), d(x0, h, z1)], 1, &mut t);
        (p, t)
    }

    fn area(p: &[DVec3], t: &Tri) -> f64 {
        let q = t.v.map(|i| p[i as usize]);
        0.5 * (q[1] - q[0]).cross(q[2] - q[0]).length()
    }

    /// No vertex of a surface lies strictly inside an edge of the same surface (no T-vertices, so
    /// no cracks; separate surfaces only touch), and every corner keeps its attributes.
    fn assert_conforming(p: &[DVec3], tris: &[Tri]) {
        for t in tris {
            let used: std::collections::HashSet<u32> =
                tris.iter().filter(|u| u.surface == t.surface).flat_map(|u| u.v).collect();
            for i in 0..3 {
                let (a, b) = (p[t.v[i] as usize], p[t.v[(i + 1) % 3] as usize]);
                for &v in &used {
                    if t.v.contains(&v) {
                        continue;
                    }
                    let x = p[v as usize];
                    let s = (x - a).dot(b - a) / (b - a).length_squared();
                    let off = (a + (b - a) * s).distance(x);
                    assert!(!(s > 1e-9 && s < 1.0 - 1e-9 && off < 1e-9), "vertex {v} at {x} inside edge {a} – {b}");
                }
            }
            for (k, &v) in t.v.iter().enumerate() {
                let q = p[v as usize];
                let want = Vec2::new((q.x + 2.0 * q.y) as f32, (q.z - q.y) as f32);
                assert!((t.uv[0][k] - want).length() < 1e-5, "uv {:?} at {q}, want {want:?}", t.uv[0][k]);
            }
        }
    }

    #[test]
    fn a_box_on_a_floor_cuts_the_floor_along_its_footprint() {
        let (mut p, t) = floor_and_box([0.3, 0.2], [0.6, 0.7], 0.4);
        let before: f64 = t.iter().map(|t| area(&p, t)).sum();
        let (out, stats, _) =
            conform(&mut p, &t, 2.0, usize::MAX, &[], CutRules::default(), &|_| false).expect("within the limit");
        // Both floor triangles are cut (the footprint crosses their shared diagonal); the box's sides
        // only touch the floor along their own edges and stay whole.
        assert_eq!(stats.cut, 2, "{stats:?}");
        assert_eq!(out.iter().filter(|t| t.surface == 1).count(), 10);
        let after: f64 = out.iter().map(|t| area(&p, t)).sum();
        assert!((after - before).abs() < 1e-12, "area {before} → {after}");
        assert_conforming(&p, &out);
        // No floor triangle straddles the footprint: each lies inside it or outside it.
        let inside = |q: DVec3| q.x > 0.3 + 1e-12 && q.x < 0.6 - 1e-12 && q.z > 0.2 + 1e-12 && q.z < 0.7 - 1e-12;
        let outside = |q: DVec3| q.x < 0.3 - 1e-12 || q.x > 0.6 + 1e-12 || q.z < 0.2 - 1e-12 || q.z > 0.7 + 1e-12;
        let under: f64 = out
            .iter()
            .filter(|t| t.surface == 0)
            .filter(|t| {
                let c = t.v.iter().map(|&i| p[i as usize]).sum::<DVec3>() / 3.0;
                let strictly_in = t.v.iter().any(|&i| inside(p[i as usize]));
                let strictly_out = t.v.iter().any(|&i| outside(p[i as usize]));
                assert!(!(strictly_in && strictly_out), "floor triangle {t:?} straddles the footprint");
                inside(c)
            })
            .map(|t| area(&p, t))
            .sum();
        assert!((under - 0.3 * 0.5).abs() < 1e-12, "area under the box {under}");
    }

    #[test]
    fn a_plate_through_a_plate_cuts_both() {
        let mut p = Vec::new();
        let mut t = Vec::new();
        let d = |x: f64, y: f64, z: f64| DVec3::new(x, y, z);
        quad(&mut p, [d(0.0, 0.0, 0.0), d(0.0, 0.0, 1.0), d(1.0, 0.0, 1.0), d(1.0, 0.0, 0.0)], 0, &mut t);
        // A vertical plate at x = 0.45 reaching from below the floor to above it, inside it in z.
        quad(&mut p, [d(0.45, -0.3, 0.2), d(0.45, -0.3, 0.8), d(0.45, 0.5, 0.8), d(0.45, 0.5, 0.2)], 1, &mut t);
        let before: Vec<f64> = [0, 1].map(|s| t.iter().filter(|t| t.surface == s).map(|t| area(&p, t)).sum()).to_vec();
        let (out, stats, _) =
            conform(&mut p, &t, 2.0, usize::MAX, &[], CutRules::default(), &|_| false).expect("within the limit");
        assert_eq!(stats.cut, 4, "{stats:?}");
        for s in [0, 1] {
            let after: f64 = out.iter().filter(|t| t.surface == s).map(|t| area(&p, t)).sum();
            assert!((after - before[s as usize]).abs() < 1e-12);
        }
        assert_conforming(&p, &out);
        // Both now have edges along the intersection, x = 0.45 and y = 0 for z from 0.2 to 0.8 (each
        // edge seen from its two triangles).
        let has_edge = |surface: u32, a: DVec3, b: DVec3| {
            let on = |x: DVec3| (x.y.abs() < 1e-12) && ((x.x - 0.45).abs() < 1e-12);
            let mut covered = 0.0;
            for t in out.iter().filter(|t| t.surface == surface) {
                for i in 0..3 {
                    let (x, y) = (p[t.v[i] as usize], p[t.v[(i + 1) % 3] as usize]);
                    if on(x) && on(y) {
                        covered += (x.z.max(y.z).min(b.z) - x.z.min(y.z).max(a.z)).max(0.0);
                    }
                }
            }
            covered
        };
        let (a, b) = (d(0.45, 0.0, 0.2), d(0.45, 0.0, 0.8));
        assert!((has_edge(1, a, b) - 1.2).abs() < 1e-9, "plate edge {}", has_edge(1, a, b));
        assert!((has_edge(0, a, b) - 1.2).abs() < 1e-9, "floor edge {}", has_edge(0, a, b));
    }

    #[test]
    fn crossing_contacts_meet_at_a_shared_vertex() {
        // A box on the floor and a plate through the floor whose intersection line crosses the
        // box's footprint edge z = 0.2 at x = 0.45.
        let (mut p, mut t) = floor_and_box([0.3, 0.2], [0.6, 0.7], 0.4);
        let d = |x: f64, y: f64, z: f64| DVec3::new(x, y, z);
        quad(&mut p, [d(0.45, -0.3, 0.05), d(0.45, -0.3, 0.35), d(0.45, 0.1, 0.35), d(0.45, 0.1, 0.05)], 2, &mut t);
        let before: f64 = t.iter().filter(|t| t.surface == 0).map(|t| area(&p, t)).sum();
        let (out, stats, _) =
            conform(&mut p, &t, 2.0, usize::MAX, &[], CutRules::default(), &|_| false).expect("within the limit");
        assert!(stats.cut >= 4, "{stats:?}");
        let after: f64 = out.iter().filter(|t| t.surface == 0).map(|t| area(&p, t)).sum();
        assert!((after - before).abs() < 1e-12);
        assert_conforming(&p, &out);
        let crossing = d(0.45, 0.0, 0.2);
        let at = out.iter().filter(|t| t.surface == 0 && t.v.iter().any(|&v| p[v as usize].distance(crossing) < 1e-12));
        assert!(at.count() >= 4, "the two contact lines cross at a floor vertex");
    }

    #[test]
    fn surfaces_that_only_share_edges_are_left_alone() {
        // A closed cube: every pair meets along a common edge, so nothing is cut.
        let mut p = Vec::new();
        let mut t = Vec::new();
        let c = |i: u32| DVec3::new(f64::from(i & 1), f64::from((i >> 1) & 1), f64::from((i >> 2) & 1));
        p.extend((0..8).map(c));
        for q in [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]] {
            t.push(tri([q[0], q[1], q[2]], 0, &p));
            t.push(tri([q[0], q[2], q[3]], 0, &p));
        }
        let (out, stats, _) =
            conform(&mut p, &t, 2.0, usize::MAX, &[], CutRules::default(), &|_| false).expect("within the limit");
        assert_eq!(stats, ContactStats::default());
        assert_eq!(out.len(), t.len());
        assert_eq!(p.len(), 8);
    }

    #[test]
    fn the_limit_is_honoured() {
        let (mut p, t) = floor_and_box([0.3, 0.2], [0.6, 0.7], 0.4);
        assert!(conform(&mut p, &t, 2.0, t.len(), &[], CutRules::default(), &|_| false).is_none());
    }

    #[test]
    fn a_segment_just_outside_an_edge_misses_the_triangle() {
        // One end a hair outside the edge y = 0 (within the snap), the other far outside it: the
        // segment misses the triangle. The old rule kept it whole, ends 1 km away included.
        let tri = [DVec3::ZERO, DVec3::X, DVec3::Y];
        let plane = Plane { n: DVec3::Z, d: 0.0 };
        let snap = 1e-6;
        let (a, b) = (DVec3::new(0.5, -0.5 * snap, 0.0), DVec3::new(1000.0, -1000.0, 0.0));
        assert_eq!(clip_to_triangle(&tri, plane, a, b, Clip { snap, strict: true }), None);
        assert_eq!(clip_to_triangle(&tri, plane, a, b, Clip { snap, strict: false }), Some([a, b]));
        // A segment through the inside is clipped the same by both rules.
        let (a, b) = (DVec3::new(-1.0, 0.25, 0.0), DVec3::new(2.0, 0.25, 0.0));
        for strict in [true, false] {
            let [p, q] = clip_to_triangle(&tri, plane, a, b, Clip { snap, strict }).expect("crosses");
            assert!(p.distance(DVec3::new(0.0, 0.25, 0.0)) < 1e-12 && q.distance(DVec3::new(0.75, 0.25, 0.0)) < 1e-12);
        }
    }
}
