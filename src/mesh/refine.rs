//! Conforming longest-edge bisection (Rivara 1984).
//!
//! A triangle is split at the midpoint of its longest edge into two; a triangle that finds a midpoint
//! already created on one of its edges (by the neighbour across it) must split too, until no
//! triangle has a "hanging" vertex on an edge. The result is conforming (every edge is shared whole by
//! its two triangles: no T-vertices, no cracks), angles stay bounded below by half the input's
//! smallest angle, and right isosceles triangles (split quads) stay right isosceles. Ties between
//! equally long edges are broken by a global edge order, so two neighbours always agree.

use crate::cancel::{Interrupt, Interrupted};
use glam::{DVec3, Vec2, Vec3};
use std::collections::{BTreeMap, HashMap};

/// A triangle in refinement. `n` are the file's corner normals (zero when it gave none); `tag` is
/// inherited by both children of a split (the shooting patch a triangle belongs to).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tri {
    pub v: [u32; 3],
    pub n: [Vec3; 3],
    pub surface: u32,
    pub tag: u32,
    /// Splits still owed to adaptive refinement (each child owes one fewer).
    pub split: u8,
    /// Corner texture coordinates, sets 0 and 1 (zero when the surface has none).
    pub uv: [[Vec2; 3]; 2],
    /// Where the triangle sits in the bisection tree of the shooting patch it came from: bit `k` of
    /// `path` says which child it took at split `k` (0: the one holding the split edge's first
    /// vertex); `depth` splits in all, [`LOST`] once too deep to record.
    pub path: u32,
    pub depth: u8,
}

/// [`Tri::depth`] of a triangle split more than 31 times below its patch: no tree is recorded.
pub const LOST: u8 = u8::MAX;

impl Tri {
    /// A triangle of the input: no splits recorded yet.
    pub fn new(v: [u32; 3], n: [Vec3; 3], surface: u32, uv: [[Vec2; 3]; 2]) -> Self {
        Tri { v, n, surface, tag: 0, split: 0, uv, path: 0, depth: 0 }
    }
}

/// Counts for reports and tuning.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RefineStats {
    /// Trial refinements run to meet the element budget.
    pub evaluations: usize,
    /// Extra passes needed to remove hanging vertices after the first.
    pub closure_passes: usize,
}

fn edge_key(a: u32, b: u32) -> u64 {
    (u64::from(a.min(b)) << 32) | u64::from(a.max(b))
}

/// Index `i` of the longest edge `(v[i], v[i+1])`, with ties broken by the edge key.
fn longest_edge(t: &Tri, p: &[DVec3]) -> (usize, f64) {
    let mut best = (0, -1.0, 0u64);
    for i in 0..3 {
        let (a, b) = (t.v[i], t.v[(i + 1) % 3]);
        let l2 = p[a as usize].distance_squared(p[b as usize]);
        let key = edge_key(a, b);
        if l2 > best.1 || (l2 == best.1 && key < best.2) {
            best = (i, l2, key);
        }
    }
    (best.0, best.1)
}

struct Bisector<'a> {
    positions: &'a mut Vec<DVec3>,
    midpoints: HashMap<u64, u32>,
}

impl Bisector<'_> {
    fn hanging(&self, t: &Tri) -> bool {
        (0..3).any(|i| self.midpoints.contains_key(&edge_key(t.v[i], t.v[(i + 1) % 3])))
    }

    fn bisect(&mut self, t: &Tri) -> [Tri; 2] {
        let (i, _) = longest_edge(t, self.positions);
        let (ia, ib, ic) = (i, (i + 1) % 3, (i + 2) % 3);
        let (a, b, c) = (t.v[ia], t.v[ib], t.v[ic]);
        let positions = &mut *self.positions;
        let m = *self.midpoints.entry(edge_key(a, b)).or_insert_with(|| {
            positions.push((positions[a as usize] + positions[b as usize]) * 0.5);
            (positions.len() - 1) as u32
        });
        let (na, nb, nc) = (t.n[ia], t.n[ib], t.n[ic]);
        let nm = (na + nb).normalize_or_zero();
        let split = t.split.saturating_sub(1);
        let uv = |k: usize| (t.uv[k][ia], t.uv[k][ib], t.uv[k][ic], (t.uv[k][ia] + t.uv[k][ib]) * 0.5);
        let (u0, u1) = (uv(0), uv(1));
        let depth = if t.depth >= 31 { LOST } else { t.depth + 1 };
        let path1 = if depth == LOST { 0 } else { t.path | (1 << t.depth) };
        [
            Tri {
                v: [a, m, c],
                n: [na, nm, nc],
                surface: t.surface,
                tag: t.tag,
                split,
                uv: [[u0.0, u0.3, u0.2], [u1.0, u1.3, u1.2]],
                path: t.path,
                depth,
            },
            Tri {
                v: [m, b, c],
                n: [nm, nb, nc],
                surface: t.surface,
                tag: t.tag,
                split,
                uv: [[u0.3, u0.1, u0.2], [u1.3, u1.1, u1.2]],
                path: path1,
                depth,
            },
        ]
    }
}

/// Refines `input`, splitting every triangle for which `split` holds (judged again on each child) and
/// then whatever conformity requires. New vertices are appended to `positions`. Gives up (`None`) as
/// soon as the result would hold more than `limit` triangles.
pub fn refine(
    positions: &mut Vec<DVec3>,
    input: &[Tri],
    split: &dyn Fn(&Tri, &[DVec3]) -> bool,
    limit: usize,
) -> Option<(Vec<Tri>, usize)> {
    let mut bis = Bisector { positions, midpoints: HashMap::new() };
    let mut out = Vec::with_capacity(input.len() * 2);
    let mut stack: Vec<Tri> = Vec::new();
    for t in input {
        stack.push(*t);
        while let Some(t) = stack.pop() {
            if split(&t, bis.positions) || bis.hanging(&t) {
                stack.extend(bis.bisect(&t));
            } else {
                out.push(t);
            }
            if out.len() + stack.len() > limit {
                return None;
            }
        }
    }
    // Triangles finished before a neighbour split their edge now hold a hanging vertex.
    let mut passes = 0;
    loop {
        let mut changed = false;
        let mut next = Vec::with_capacity(out.len());
        for t in out.drain(..) {
            stack.push(t);
            while let Some(t) = stack.pop() {
                if bis.hanging(&t) {
                    changed = true;
                    stack.extend(bis.bisect(&t));
                } else {
                    next.push(t);
                }
            }
        }
        out = next;
        if out.len() > limit {
            return None;
        }
        if !changed {
            break;
        }
        passes += 1;
    }
    Some((out, passes))
}

/// Splits every tag (shooting patch) holding more than `cap` triangles into the two subtrees below
/// its root, again and again, so that no patch grows past `cap` under adaptive refinement: a patch
/// shoots as one (one hemicube, one eye), and one that has grown across a shadow edge would shoot
/// a hard-edged average of very different light. A tag whose triangles are not all below a split
/// (depth 0, or too deep to record) is left whole; the draw list checks each tag's tree anyway.
pub fn cap_tags(tris: &mut [Tri], cap: usize) {
    let cap = cap.max(1);
    loop {
        // In tag order, because new tags are numbered in it, and tags order the hemicube's draw list
        // (whose order decides depth ties): a hash map's order would change from run to run, and
        // with it the solution.
        let mut count: BTreeMap<u32, (usize, bool)> = BTreeMap::new();
        for t in tris.iter() {
            let c = count.entry(t.tag).or_insert((0, true));
            c.0 += 1;
            c.1 &= t.depth >= 1 && t.depth != LOST;
        }
        let mut next = tris.iter().map(|t| t.tag).max().map_or(0, |m| m + 1);
        let mut fresh: HashMap<u32, u32> = HashMap::new();
        for (&tag, &(n, splittable)) in &count {
            if n > cap && splittable {
                fresh.insert(tag, next);
                next += 1;
            }
        }
        if fresh.is_empty() {
            return;
        }
        for t in tris.iter_mut() {
            if let Some(&other) = fresh.get(&t.tag) {
                if t.path & 1 == 1 {
                    t.tag = other;
                }
                t.path >>= 1;
                t.depth -= 1;
            }
        }
    }
}

/// Uniform refinement: no edge longer than `h` (`None` past `limit` triangles).
pub fn uniform(positions: &mut Vec<DVec3>, input: &[Tri], h: f64, limit: usize) -> Option<(Vec<Tri>, usize)> {
    let h2 = h * h;
    refine(positions, input, &|t, p| longest_edge(t, p).1 > h2, limit)
}

/// Two-level uniform refinement: patches with edges up to `h · patch_scale` (each tagged with its
/// index), then elements with edges up to `h` inside them. `patch_scale = 1` makes every element its
/// own patch.
pub fn two_level(
    positions: &mut Vec<DVec3>,
    input: &[Tri],
    h: f64,
    patch_scale: f64,
    limit: usize,
) -> Option<(Vec<Tri>, usize)> {
    let (mut coarse, p1) = uniform(positions, input, h * patch_scale.max(1.0), limit)?;
    for (i, t) in coarse.iter_mut().enumerate() {
        t.tag = i as u32;
        (t.path, t.depth) = (0, 0);
    }
    if patch_scale <= 1.0 {
        return Some((coarse, p1));
    }
    let (fine, p2) = uniform(positions, &coarse, h, limit)?;
    Some((fine, p1 + p2))
}

/// A refinement that met the budget.
struct Fit {
    h: f64,
    count: usize,
    positions: Vec<DVec3>,
    tris: Vec<Tri>,
}

/// Factor between successive edge lengths while [`to_budget`] brackets the budget.
const STEP: f64 = 1.6;
/// Most steps of the bracketing.
const BRACKET_STEPS: usize = 60;
/// Most bisections of the bracket.
const NARROW_STEPS: usize = 10;
/// Relative width of the bracket at which bisection stops.
const NARROW_ENOUGH: f64 = 1e-3;

/// A refinement to the budget: positions, triangles, the edge length `h` they were refined to
/// (infinite if none fitted) and the search's counts.
pub type Refined = (Vec<DVec3>, Vec<Tri>, f64, RefineStats);

/// Which fit bounds the bracket [`to_budget`] narrows from above (its other end is the coarsest
/// miss). Both keep the refinement with the most elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Narrowing {
    /// The fit with the most elements (meshing versions 1 to 5). A trial that fits with no more
    /// elements leaves the bracket as it was, so the next trial repeats it until the steps run
    /// out and the search can stop short (a two-sided 3 m × 2 m rectangle, budget 90: 48
    /// elements where 64 fit). Kept so that a kept job is rebuilt to the mesh it was solved on.
    MostElements,
    /// The finest fit, the smallest `h` that met the budget (meshing version 6 and later): every
    /// trial shrinks the bracket.
    FinestFit,
}

/// Finds the edge length whose [`two_level`] refinement gives the most elements not above `budget`
/// (elements per triangle from `sides`), by bracketing and bisection on log h, the bracket's upper
/// end chosen by `narrowing`. The input must have fewer elements than the budget. `interrupted` is
/// polled before each trial refinement.
pub fn to_budget(
    positions: Vec<DVec3>,
    input: Vec<Tri>,
    budget: usize,
    patch_scale: f64,
    sides: &dyn Fn(&Tri) -> usize,
    narrowing: Narrowing,
    interrupted: Interrupt<'_>,
) -> Result<Refined, Interrupted> {
    let mut search = Search {
        positions: &positions,
        input: &input,
        budget,
        patch_scale,
        sides,
        narrowing,
        interrupted,
        stopped: false,
        best: None,
        finest_fit: None,
        too_fine: None,
        stats: RefineStats::default(),
    };
    // Right isosceles elements with hypotenuse in (h/√2, h] have area h²/8 … h²/4.
    search.bracket((6.0 * element_area(&positions, &input, sides) / budget as f64).sqrt());
    search.narrow();
    let Search { best, stats, stopped, .. } = search;
    if stopped {
        return Err(Interrupted);
    }
    Ok(match best {
        Some(f) => (f.positions, f.tris, f.h, stats),
        None => (positions, input, f64::INFINITY, stats),
    })
}

/// Total area of the elements `input` makes, m²: each triangle's area times its `sides`.
fn element_area(positions: &[DVec3], input: &[Tri], sides: &dyn Fn(&Tri) -> usize) -> f64 {
    input
        .iter()
        .map(|t| {
            let p = t.v.map(|i| positions[i as usize]);
            0.5 * (p[1] - p[0]).cross(p[2] - p[0]).length() * sides(t) as f64
        })
        .sum()
}

/// [`to_budget`]'s search over the edge length `h`: what the refinements tried so far found.
struct Search<'a> {
    positions: &'a [DVec3],
    input: &'a [Tri],
    budget: usize,
    patch_scale: f64,
    sides: &'a dyn Fn(&Tri) -> usize,
    narrowing: Narrowing,
    interrupted: Interrupt<'a>,
    /// Set once `interrupted` fired: no further trial is made.
    stopped: bool,
    /// The refinement with the most elements within the budget.
    best: Option<Fit>,
    /// The smallest `h` whose refinement met the budget.
    finest_fit: Option<f64>,
    /// The largest `h` whose refinement exceeded the budget.
    too_fine: Option<f64>,
    stats: RefineStats,
}

impl Search<'_> {
    /// Refines at edge length `h` and returns whether that met the budget; keeps the refinement if
    /// it is the best so far, or `h` if it is the coarsest miss.
    fn consider(&mut self, h: f64) -> bool {
        self.stopped |= (self.interrupted)();
        if self.stopped {
            return false;
        }
        self.stats.evaluations += 1;
        let mut pos = self.positions.to_vec();
        let fit = two_level(&mut pos, self.input, h, self.patch_scale, self.budget).and_then(|(tris, passes)| {
            self.stats.closure_passes = passes;
            let count: usize = tris.iter().map(self.sides).sum();
            (count <= self.budget).then_some(Fit { h, count, positions: pos, tris })
        });
        match fit {
            Some(f) => {
                if self.finest_fit.is_none_or(|t| h < t) {
                    self.finest_fit = Some(h);
                }
                if self.best.as_ref().is_none_or(|b| f.count > b.count) {
                    self.best = Some(f);
                }
                true
            }
            None => {
                if self.too_fine.is_none_or(|t| h > t) {
                    self.too_fine = Some(h);
                }
                false
            }
        }
    }

    /// Tries `h`, then steps by [`STEP`] (finer after a fit, coarser after a miss) until there is
    /// both a fit and a miss, in at most [`BRACKET_STEPS`] steps.
    fn bracket(&mut self, mut h: f64) {
        let mut fits = self.consider(h);
        for _ in 0..BRACKET_STEPS {
            if self.stopped || (self.best.is_some() && self.too_fine.is_some()) {
                break;
            }
            h = if fits { h / STEP } else { h * STEP };
            fits = self.consider(h);
        }
    }

    /// Tries the geometric mean of the bracket's ends (the fit [`Narrowing`] names and the coarsest
    /// miss), again and again (at most [`NARROW_STEPS`] times), until they are within
    /// [`NARROW_ENOUGH`] of each other or a fit meets the budget exactly.
    fn narrow(&mut self) {
        for _ in 0..NARROW_STEPS {
            let fit = match self.narrowing {
                Narrowing::MostElements => self.best.as_ref().map(|b| b.h),
                Narrowing::FinestFit => self.finest_fit,
            };
            let (Some(hi), Some(lo)) = (fit, self.too_fine) else {
                break;
            };
            if self.stopped
                || hi / lo < 1.0 + NARROW_ENOUGH
                || self.best.as_ref().is_some_and(|b| b.count == self.budget)
            {
                break;
            }
            self.consider((hi * lo).sqrt());
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;

    fn quad() -> (Vec<DVec3>, Vec<Tri>) {
        rectangle(DVec3::ZERO, 1.0, 1.0)
    }

    /// A `w` × `h` rectangle with its corner at `o`, as two triangles.
    fn rectangle(o: DVec3, w: f64, h: f64) -> (Vec<DVec3>, Vec<Tri>) {
        let p = vec![o, o + DVec3::new(w, 0.0, 0.0), o + DVec3::new(w, h, 0.0), o + DVec3::new(0.0, h, 0.0)];
        let t = |v| Tri::new(v, [Vec3::ZERO; 3], 0, [[Vec2::ZERO; 3]; 2]);
        (p, vec![t([0, 1, 2]), t([0, 2, 3])])
    }

    /// Every edge of a conforming mesh is used by at most two triangles, once in each direction,
    /// and no vertex lies strictly inside another triangle's edge (a T-vertex, where Gouraud
    /// shading would crack).
    pub(crate) fn assert_conforming(p: &[DVec3], tris: &[[u32; 3]]) {
        let mut directed = std::collections::HashSet::new();
        for t in tris {
            for i in 0..3 {
                assert!(directed.insert((t[i], t[(i + 1) % 3])), "edge used twice in one direction");
            }
        }
        let used: std::collections::HashSet<u32> = tris.iter().flatten().copied().collect();
        for t in tris {
            for i in 0..3 {
                let (a, b) = (p[t[i] as usize], p[t[(i + 1) % 3] as usize]);
                for &v in &used {
                    let q = p[v as usize];
                    if v == t[i] || v == t[(i + 1) % 3] {
                        continue;
                    }
                    let s = (q - a).dot(b - a) / (b - a).length_squared();
                    let off = (q - a - (b - a) * s).length();
                    assert!(!(s > 1e-9 && s < 1.0 - 1e-9 && off < 1e-12), "T-vertex {q:?} on edge {a:?}-{b:?}");
                }
            }
        }
    }

    #[test]
    fn uniform_refinement_is_conforming_and_area_preserving() {
        let (mut p, t) = quad();
        let (out, _) = uniform(&mut p, &t, 0.2, usize::MAX).unwrap();
        assert!(out.len() >= 32);
        let area: f64 = out
            .iter()
            .map(|t| {
                let q = t.v.map(|i| p[i as usize]);
                0.5 * (q[1] - q[0]).cross(q[2] - q[0]).length()
            })
            .sum();
        assert!((area - 1.0).abs() < 1e-12);
        assert_conforming(&p, &out.iter().map(|t| t.v).collect::<Vec<_>>());
        for t in &out {
            assert!(longest_edge(t, &p).1.sqrt() <= 0.2 + 1e-12);
        }
    }

    #[test]
    fn local_refinement_propagates_to_neighbours() {
        let (mut p, t) = quad();
        // Split only triangles touching the origin, deeply.
        let (out, _) = refine(
            &mut p,
            &t,
            &|t, p| t.v.iter().any(|&i| p[i as usize].length() < 1e-12) && longest_edge(t, p).1 > 0.01,
            usize::MAX,
        )
        .unwrap();
        assert_conforming(&p, &out.iter().map(|t| t.v).collect::<Vec<_>>());
        assert!(out.len() > 10);
    }

    /// Capping splits a grown patch into whole subtrees of its bisection tree: no tag keeps more
    /// than the cap, none is emptied, and each tag's triangles still agree on one root (their
    /// recorded paths, read from the root, are unique and end at distinct leaves).
    #[test]
    fn capped_tags_are_subtrees() {
        let (mut p, t) = quad();
        // Two patches (the quad's halves), refined unevenly: deep at the origin.
        let mut t = t;
        t[1].tag = 1;
        let (mut out, _) = refine(
            &mut p,
            &t,
            &|t, p| t.v.iter().any(|&i| p[i as usize].length() < 1e-12) && longest_edge(t, p).1 > 1e-4,
            usize::MAX,
        )
        .unwrap();
        let before = out.len();
        cap_tags(&mut out, 5);
        assert_eq!(out.len(), before);
        let mut by_tag: HashMap<u32, Vec<&Tri>> = HashMap::new();
        for t in &out {
            by_tag.entry(t.tag).or_default().push(t);
        }
        assert!(by_tag.len() >= before / 5, "{} tags for {before} triangles", by_tag.len());
        for (tag, tris) in &by_tag {
            assert!(tris.len() <= 5 || tris.iter().any(|t| t.depth == 0), "tag {tag}: {}", tris.len());
            // Within a tag, no path is a prefix of another (a complete, consistent tree).
            for a in tris {
                for b in tris {
                    if std::ptr::eq(*a, *b) {
                        continue;
                    }
                    let d = a.depth.min(b.depth) as u32;
                    let mask = if d >= 32 { u32::MAX } else { (1u32 << d) - 1 };
                    assert!(
                        a.path & mask != b.path & mask || a.depth == b.depth && a.path != b.path,
                        "tag {tag}: paths {:b}/{} and {:b}/{} overlap",
                        a.path,
                        a.depth,
                        b.path,
                        b.depth
                    );
                }
            }
        }
    }

    /// New tags are numbered the same way on every call (they order the shooting patches, and
    /// same input must give the same output): many patches split at once, twice.
    #[test]
    fn capped_tags_are_numbered_the_same_every_time() {
        let (mut p, t) = quad();
        let (patches, _) = two_level(&mut p, &t, 0.05, 4.0, usize::MAX).unwrap();
        let tags = patches.iter().map(|t| t.tag).collect::<std::collections::HashSet<_>>().len();
        assert!(tags >= 32, "{tags} patches");
        let capped = || {
            let mut tris = patches.clone();
            cap_tags(&mut tris, 4);
            tris
        };
        let first = capped();
        assert!(first.iter().any(|t| t.tag as usize >= tags), "nothing was split");
        // A cap no patch exceeds leaves every patch as it is.
        let mut count: HashMap<u32, usize> = HashMap::new();
        patches.iter().for_each(|t| *count.entry(t.tag).or_default() += 1);
        let mut uncapped = patches.clone();
        cap_tags(&mut uncapped, count.values().copied().max().unwrap_or(0));
        assert!(uncapped == patches);
        for _ in 0..3 {
            assert!(capped() == first);
        }
    }

    /// A split corner takes the mean of its edge's ends: texture coordinates linear over the
    /// input stay linear (each corner's equal to its position's), a flat surface's normals stay
    /// its normal, and curved normals stay unit and inside the cone of the input's corners.
    #[test]
    fn split_corners_interpolate_their_edge_s_normals_and_texture_coordinates() {
        let (p0, t) = quad();
        let uv = |t: &Tri| t.v.map(|i| p0[i as usize].truncate().as_vec2());
        for curved in [false, true] {
            let normal = |i: u32| {
                let q = p0[i as usize];
                if curved {
                    Vec3::new(q.x as f32 - 0.5, q.y as f32 - 0.5, 1.0).normalize()
                } else {
                    Vec3::Z
                }
            };
            let input: Vec<Tri> = t.iter().map(|t| Tri::new(t.v, t.v.map(normal), 0, [uv(t), uv(t)])).collect();
            let mut p = p0.clone();
            let (out, _) = uniform(&mut p, &input, 0.15, usize::MAX).expect("no limit");
            assert!(out.len() >= 64, "{} triangles", out.len());
            let lowest = (0..4).map(|i| normal(i).z).fold(1.0f32, f32::min);
            for t in &out {
                for k in 0..3 {
                    let q = p[t.v[k] as usize].truncate().as_vec2();
                    for set in 0..2 {
                        assert!((t.uv[set][k] - q).length() < 1e-6, "uv {} at {q}", t.uv[set][k]);
                    }
                    let n = t.n[k];
                    // The centre is the first split's midpoint, of the diagonal from (0, 0) to
                    // (1, 1), whose ends' normals lean opposite ways: their mean is straight up.
                    if (q - Vec2::splat(0.5)).length() < 1e-9 {
                        assert!((n - Vec3::Z).length() < 1e-6, "normal {n} at the centre");
                    }
                    if curved {
                        assert!((n.length() - 1.0).abs() < 1e-5 && n.z >= lowest - 1e-6, "normal {n} at {q}");
                    } else {
                        assert_eq!(n, Vec3::Z, "at {q}");
                    }
                }
            }
        }
    }

    /// The longest edge, whatever the vertex order: the 3-4-5 triangle's hypotenuse, and between
    /// two equal longest edges the one of the smaller key (vertices 0 and 2 of an isosceles
    /// triangle whose apex is vertex 2), so both triangles of a shared edge choose alike.
    #[test]
    fn the_longest_edge_is_found_in_every_vertex_order() {
        let orders = [[0, 1, 2], [1, 2, 0], [2, 0, 1], [0, 2, 1], [2, 1, 0], [1, 0, 2]];
        let cases = [
            ([DVec3::ZERO, DVec3::new(3.0, 0.0, 0.0), DVec3::new(0.0, 4.0, 0.0)], [1, 2], 25.0),
            ([DVec3::ZERO, DVec3::new(2.0, 0.0, 0.0), DVec3::new(1.0, 3.0, 0.0)], [0, 2], 10.0),
        ];
        for (p, ends, l2) in cases {
            for v in orders {
                let t = Tri::new(v, [Vec3::ZERO; 3], 0, [[Vec2::ZERO; 3]; 2]);
                let (i, found) = longest_edge(&t, &p);
                let mut edge = [v[i], v[(i + 1) % 3]];
                edge.sort();
                assert_eq!((edge, found), (ends, l2), "vertex order {v:?}");
            }
        }
    }

    /// Each triangle counts once per element it makes.
    #[test]
    fn element_area_counts_each_side() {
        let (p, t) = rectangle(DVec3::new(0.5, 3.0, 0.0), 3.0, 2.0);
        assert!((element_area(&p, &t, &|_| 1) - 6.0).abs() < 1e-12);
        assert!((element_area(&p, &t, &|_| 2) - 12.0).abs() < 1e-12);
    }

    /// Twelve right triangles apart from each other, their legs 2^(k/8) m for k = 0 … 11: a
    /// refinement's count grows by many small steps as h shrinks.
    fn many_sizes() -> (Vec<DVec3>, Vec<Tri>) {
        let mut p = Vec::new();
        let mut t = Vec::new();
        for k in 0..12u32 {
            let (o, leg) = (DVec3::new(3.0 * f64::from(k), 0.0, 0.0), 2f64.powf(f64::from(k) / 8.0));
            p.extend([o, o + DVec3::X * leg, o + DVec3::Y * leg]);
            t.push(Tri::new([3 * k, 3 * k + 1, 3 * k + 2], [Vec3::ZERO; 3], 0, [[Vec2::ZERO; 3]; 2]));
        }
        (p, t)
    }

    /// The search finds the most elements within the budget, to within the bracket it narrows to:
    /// at least as many as the finest fit that a plain bisection of log h to machine precision
    /// finds (the count only grows as h shrinks) has at an edge length longer by twice that width.
    /// For one- and two-sided input, on the unit quad, an offset rectangle and graded triangles;
    /// [`Narrowing::MostElements`] falls short on the rectangle (pinned below).
    #[test]
    fn the_budget_search_finds_the_most_elements_within_the_budget() {
        let inputs = [quad(), rectangle(DVec3::new(0.5, 3.0, 0.0), 3.0, 2.0), many_sizes()];
        for (narrowing, (input, (p, t))) in [Narrowing::FinestFit, Narrowing::MostElements]
            .into_iter()
            .flat_map(|n| inputs.iter().enumerate().map(move |i| (n, i)))
        {
            let exact = narrowing == Narrowing::FinestFit || input != 1;
            for sides in [1usize, 2] {
                for budget in [33, 40, 90, 137, 333, 700, 1000, 2500, 5000] {
                    let count_at = |h: f64| {
                        let mut q = p.clone();
                        let fine = two_level(&mut q, t, h, 4.0, budget);
                        fine.map(|(tris, _)| tris.len() * sides).filter(|&c| c <= budget)
                    };
                    let (mut fit, mut miss) = (16.0f64, 1e-4f64);
                    for _ in 0..60 {
                        let mid = (fit * miss).sqrt();
                        if count_at(mid).is_some() {
                            fit = mid
                        } else {
                            miss = mid
                        }
                    }
                    let near_most = count_at(fit * (1.0 + 2.0 * NARROW_ENOUGH)).expect("a fit");
                    let side_count = |_: &Tri| sides;
                    let (_, tris, _, stats) =
                        to_budget(p.clone(), t.clone(), budget, 4.0, &side_count, narrowing, &crate::cancel::never)
                            .expect("never");
                    let count = tris.len() * sides;
                    assert!(
                        count <= budget && (count >= near_most || !exact),
                        "{narrowing:?}, {} input triangles, {sides} sides, budget {budget}: {count} against \
                         {near_most}, at most {} ({} trials)",
                        t.len(),
                        count_at(fit).unwrap_or(0),
                        stats.evaluations
                    );
                    // The first guess, from the area, is a step or two from the bracket.
                    assert!(stats.evaluations <= 3 + NARROW_STEPS, "{} trials", stats.evaluations);
                }
            }
        }
    }

    /// The search stops as soon as it can: at a trial that meets the budget exactly (on the unit
    /// quad the area's first guess does, for a budget of 2·4^k elements), else once its bracket
    /// is within [`NARROW_ENOUGH`]. The quad's first guess fits and the next trial, a [`STEP`]
    /// finer, does not, so the narrowing halves log [`STEP`] until it is below
    /// log(1 + [`NARROW_ENOUGH`]): `⌈log₂(ln STEP / ln(1 + NARROW_ENOUGH))⌉` trials, fewer than
    /// [`NARROW_STEPS`]. (With [`Narrowing::MostElements`] a stalled bracket can take them all.)
    #[test]
    fn the_budget_search_stops_as_soon_as_it_can() {
        let bisections = (STEP.ln() / NARROW_ENOUGH.ln_1p()).log2().ceil() as usize;
        assert!(bisections < NARROW_STEPS);
        let (p, t) = quad();
        for sides in [1usize, 2] {
            let side_count = |_: &Tri| sides;
            for (budget, trials) in [(64, 2), (128, 2), (90, 2 + bisections), (1000, 2 + bisections)] {
                let finest = Narrowing::FinestFit;
                let refined = to_budget(p.clone(), t.clone(), budget, 4.0, &side_count, finest, &crate::cancel::never);
                let (_, tris, _, stats) = refined.expect("never");
                let exact = tris.len() * sides == budget;
                assert_eq!((stats.evaluations, exact), (trials, trials == 2), "{sides} sides, budget {budget}");
            }
        }
    }

    /// [`Narrowing::MostElements`] keeps the meshes of meshing versions 1 to 5, shortfall and
    /// all (a kept job is rebuilt to the mesh it was solved on): the count its doc gives, and
    /// what [`Narrowing::FinestFit`] finds instead.
    #[test]
    fn the_most_elements_narrowing_keeps_its_shortfall() {
        let (p, t) = rectangle(DVec3::new(0.5, 3.0, 0.0), 3.0, 2.0);
        let two_sided = |_: &Tri| 2;
        let count = |narrowing| {
            let refined = to_budget(p.clone(), t.clone(), 90, 4.0, &two_sided, narrowing, &crate::cancel::never);
            refined.expect("never").1.len() * 2
        };
        assert_eq!((count(Narrowing::MostElements), count(Narrowing::FinestFit)), (48, 64));
    }

    /// An interrupted search returns no mesh.
    #[test]
    fn an_interrupted_budget_search_stops() {
        let (p, t) = quad();
        let side_count = |_: &Tri| 1;
        for narrowing in [Narrowing::MostElements, Narrowing::FinestFit] {
            assert!(to_budget(p.clone(), t.clone(), 1000, 4.0, &side_count, narrowing, &|| true).is_err());
        }
    }

    proptest! {
        #[test]
        fn random_triangle_fans_refine_conformingly(
            pts in prop::collection::vec((-1.0f64..1.0, -1.0f64..1.0), 3..8),
            h in 0.2f64..1.0,
        ) {
            // A fan around the origin: neighbours share edges with different lengths.
            let mut p = vec![DVec3::ZERO];
            let mut angles: Vec<f64> = pts.iter().map(|(x, y)| y.atan2(*x)).collect();
            angles.sort_by(f64::total_cmp);
            angles.dedup_by(|a, b| (*a - *b).abs() < 0.2);
            prop_assume!(angles.len() >= 3);
            for (i, a) in angles.iter().enumerate() {
                let r = 0.5 + 0.5 * pts[i % pts.len()].0.abs();
                p.push(DVec3::new(r * a.cos(), r * a.sin(), 0.0));
            }
            let n = angles.len() as u32;
            let tris: Vec<Tri> = (0..n)
                .filter(|&i| {
                    let d = angles[((i + 1) % n) as usize] - angles[i as usize];
                    d.rem_euclid(std::f64::consts::TAU) < std::f64::consts::PI - 0.1
                })
                .map(|i| Tri::new([0, i + 1, (i + 1) % n + 1], [Vec3::ZERO; 3], 0, [[Vec2::ZERO; 3]; 2]))
                .collect();
            prop_assume!(!tris.is_empty());
            let (out, _) = uniform(&mut p, &tris, h, usize::MAX).unwrap();
            assert_conforming(&p, &out.iter().map(|t| t.v).collect::<Vec<_>>());
        }
    }
}
