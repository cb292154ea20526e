//! Meshing to covers: a one-sided surface lying just in front of another and parallel to it (a
//! light panel mounted a hair below the ceiling, a picture hung flat on a wall) hides the part of
//! the other under it.
//!
//! That covered part receives almost nothing: the cover's back does not radiate, and the gap lets
//! in only light at grazing angles. Yet the camera sees it, edge-on through the gap, as a thin dark
//! band along the cover's rim. A uniform mesh puts elements across the cover's outline, half under
//! it and half in the open; their values mix the two, and display smoothing draws the band in the
//! open surface's light (the Cornell box's ceiling along its light panel, one pixel row wide, was
//! the largest single share of its error against a path tracer; README, accuracy). Cutting the
//! covered triangle along the cover's outline, projected onto it along its normal, puts element
//! edges exactly there; the elements inside are then buried
//! ([`crate::accel::visibility::buried_elements`]: the ray along their normal meets the cover's
//! back within [`COVER_GAP`]), and the outline is a display discontinuity
//! ([`super::shadow::LineIndex`]) so the buried side keeps its own (dark) corner values.
//!
//! A cover is a one-sided triangle parallel to the receiver, wholly on the receiver's radiating
//! side at a distance of at most [`COVER_GAP`] of the scene's extent, its back toward the receiver.
//! Its outline edges are the edges where its planar piece ends: the rim of an open surface, or an
//! edge whose other face is not in its plane. Coplanar triangles are the contact cuts' business.

use super::contact::{clip_to_triangle, Clip, Plane};
use super::refine::Tri;
use super::shadow::{edge_faces, line_key, Discontinuity, ShadowCuts};
use glam::DVec3;
use std::collections::HashMap;

/// How far in front of a surface, as a fraction of the scene's bounding-box diagonal, a parallel
/// one-sided surface still covers it (half a centimetre in a one-metre room).
pub const COVER_GAP: f64 = 5e-3;

/// Most pairs of parallel triangles a hair apart tested; above it (a finely tessellated rug on a
/// finely tessellated floor) the covers are left to the mesh as it is, and counted as skipped.
const MAX_TESTS: usize = 1_000_000;

/// Parallel normals agree to this (cosine of the angle between them, from 1).
pub const PARALLEL: f64 = 1e-9;

/// Cuts of `tris` along the outlines of their covers (see the module docs). `planes` are the
/// triangles' planes; `two_sided` says which triangles radiate from both sides (either side can be
/// covered); `extent` is the scene's bounding-box diagonal; `clip.snap` the distance below which
/// points coincide. `skipped` counts 1 if the pairs exceeded [`MAX_TESTS`]; `silhouettes` counts the
/// outline edges that cut something.
pub(super) fn cover_cuts(
    positions: &[DVec3],
    tris: &[Tri],
    planes: &[Plane],
    two_sided: &dyn Fn(&Tri) -> bool,
    extent: f64,
    clip: Clip,
) -> ShadowCuts {
    let snap = clip.snap;
    let mut out = ShadowCuts { segments: vec![Vec::new(); tris.len()], ..ShadowCuts::default() };
    let gap = COVER_GAP * extent;
    // Triangles by direction: the normal up to sign, quantised, so only parallel ones are paired.
    let mut classes: HashMap<[i64; 3], Vec<(f64, u32)>> = HashMap::new();
    for (i, p) in planes.iter().enumerate() {
        if p.n == DVec3::ZERO {
            continue;
        }
        let big = p.n.abs().max_element();
        let k = (0..3).find(|&k| p.n[k].abs() == big).unwrap_or(0);
        let n = if p.n[k] < 0.0 { -p.n } else { p.n };
        classes
            .entry(n.to_array().map(|c| (c * 1e6).round() as i64))
            .or_default()
            .push((n.dot(positions[tris[i].v[0] as usize]), i as u32));
    }
    let corners = |t: usize| tris[t].v.map(|i| positions[i as usize]);
    // Within a direction, runs of coplanar triangles (offsets within `snap`); every receiver of
    // one run is paired with every triangle of each run within the gap. Classes in key order and
    // pairs sorted, so the cuts (and the mesh) do not depend on hashing.
    let mut classes: Vec<_> = classes.into_iter().filter(|(_, m)| m.len() > 1).collect();
    classes.sort_unstable_by_key(|(k, _): &([i64; 3], _)| *k);
    let mut pairs: Vec<(u32, u32)> = Vec::new();
    let mut tests = 0usize;
    for (_, members) in &mut classes {
        members.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let mut runs: Vec<&[(f64, u32)]> = Vec::new();
        let mut start = 0;
        for i in 1..=members.len() {
            if i == members.len() || members[i].0 - members[start].0 > snap {
                runs.push(&members[start..i]);
                start = i;
            }
        }
        for (k, a) in runs.iter().enumerate() {
            for b in runs[k + 1..].iter().take_while(|b| b[0].0 - a[0].0 <= gap + snap) {
                tests = tests.saturating_add(a.len().saturating_mul(b.len()));
                if tests > MAX_TESTS {
                    out.skipped = 1;
                    return out;
                }
                for &(_, r) in a.iter() {
                    for &(_, c) in b.iter() {
                        pairs.push((r, c));
                        pairs.push((c, r));
                    }
                }
            }
        }
    }
    pairs.sort_unstable();
    if pairs.is_empty() {
        return out;
    }
    // Which edges end a planar piece: an edge is an outline of a cover unless every face on it
    // lies in the cover's plane.
    let edges = edge_faces(tris);
    let coplanar = |a: usize, b: usize| {
        planes[a].n.dot(planes[b].n) > 1.0 - PARALLEL
            && corners(b).iter().all(|x| (planes[a].n.dot(*x) - planes[a].d).abs() <= snap)
    };
    let mut seen: HashMap<[i64; 6], ()> = HashMap::new();
    let quantum = (snap * 1e3).max(f64::MIN_POSITIVE);
    for (r, c) in pairs.into_iter().map(|(r, c)| (r as usize, c as usize)) {
        // The classes only narrow the search: parallel is checked here.
        if two_sided(&tris[c]) || planes[c].n.dot(planes[r].n).abs() <= 1.0 - PARALLEL {
            continue;
        }
        let rt = corners(r);
        let ct = corners(c);
        // The cover in front of the receiver's radiating side, its back toward the receiver.
        let heights = ct.map(|x| planes[r].n.dot(x) - planes[r].d);
        let side = if heights.iter().all(|&h| h > snap && h <= gap) {
            1.0
        } else if two_sided(&tris[r]) && heights.iter().all(|&h| -h > snap && -h <= gap) {
            -1.0
        } else {
            continue;
        };
        if planes[c].n.dot(planes[r].n) * side <= 0.0 {
            continue;
        }
        let (lo, hi) = (rt[0].min(rt[1]).min(rt[2]), rt[0].max(rt[1]).max(rt[2]));
        let (clo, chi) = (ct[0].min(ct[1]).min(ct[2]), ct[0].max(ct[1]).max(ct[2]));
        let reach = DVec3::splat(gap + snap);
        if !((clo - reach).cmple(hi).all() && lo.cmple(chi + reach).all()) {
            continue;
        }
        for k in 0..3 {
            let (a, b) = (tris[c].v[k], tris[c].v[(k + 1) % 3]);
            let Some(faces) = edges.get(&(a.min(b), a.max(b))) else { continue };
            if faces.iter().all(|&f| coplanar(c, f as usize)) && faces.len() > 1 {
                continue;
            }
            let (p, q) = (positions[a as usize], positions[b as usize]);
            let Some(seg) = clip_to_triangle(&rt, planes[r], p, q, clip) else { continue };
            out.segments[r].push(seg);
            out.silhouettes += 1;
            // The whole outline edge on the receiver's plane is the display line (it may run on
            // across coplanar neighbours).
            let onto = |x: DVec3| x - planes[r].n * (planes[r].n.dot(x) - planes[r].d);
            let (a, b) = (onto(p), onto(q));
            if seen.insert(line_key(a, b, quantum), ()).is_none() {
                out.lines.push(Discontinuity { a, b, normal: planes[r].n });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const CLIP: Clip = Clip { snap: 1e-7, strict: true };

    fn plane_of(p: [DVec3; 3]) -> Plane {
        let n = (p[1] - p[0]).cross(p[2] - p[0]).normalize();
        Plane { n, d: n.dot(p[0]) }
    }

    /// A 1 × 1 ceiling facing down at y = 1 and a 0.4 × 0.4 panel facing down 1 mm below it: the
    /// ceiling is cut along the panel's four rim edges (not its diagonal), and nothing else is.
    #[test]
    fn a_panel_under_a_ceiling_cuts_it_along_its_rim() {
        let mut positions = vec![
            DVec3::new(0.0, 1.0, 0.0),
            DVec3::new(1.0, 1.0, 0.0),
            DVec3::new(1.0, 1.0, 1.0),
            DVec3::new(0.0, 1.0, 1.0),
        ];
        let y = 1.0 - 1e-3;
        positions.extend([
            DVec3::new(0.3, y, 0.3),
            DVec3::new(0.7, y, 0.3),
            DVec3::new(0.7, y, 0.7),
            DVec3::new(0.3, y, 0.7),
        ]);
        // Both quads wound to face −y.
        let tri = |v: [u32; 3]| Tri::new(v, [glam::Vec3::ZERO; 3], 0, [[glam::Vec2::ZERO; 3]; 2]);
        let tris = vec![tri([0, 1, 2]), tri([0, 2, 3]), tri([4, 5, 6]), tri([4, 6, 7])];
        let planes: Vec<Plane> = tris.iter().map(|t| plane_of(t.v.map(|i| positions[i as usize]))).collect();
        assert!(planes.iter().all(|p| p.n.y < -0.99));
        let cuts = cover_cuts(&positions, &tris, &planes, &|_| false, 3f64.sqrt(), CLIP);
        assert_eq!(cuts.lines.len(), 4, "{:?}", cuts.lines);
        assert!(cuts.lines.iter().all(|l| (l.a.y - 1.0).abs() < 1e-12 && (l.b.y - 1.0).abs() < 1e-12));
        assert!(cuts.segments[0].len() + cuts.segments[1].len() >= 4);
        assert!(cuts.segments[2].is_empty() && cuts.segments[3].is_empty(), "the panel is not covered by the ceiling");
        // Facing the other way (its back away from the ceiling, its light into it), the panel
        // is no cover.
        let flipped: Vec<Tri> =
            tris.iter().enumerate().map(|(i, t)| if i >= 2 { tri([t.v[0], t.v[2], t.v[1]]) } else { *t }).collect();
        let planes: Vec<Plane> = flipped.iter().map(|t| plane_of(t.v.map(|i| positions[i as usize]))).collect();
        let cuts = cover_cuts(&positions, &flipped, &planes, &|_| false, 3f64.sqrt(), CLIP);
        assert!(cuts.lines.is_empty(), "{:?}", cuts.lines);
        // Further away than the gap, it is no cover either.
        let far: Vec<DVec3> =
            positions.iter().map(|p| if p.y < 1.0 { DVec3::new(p.x, 0.9, p.z) } else { *p }).collect();
        let planes: Vec<Plane> = tris.iter().map(|t| plane_of(t.v.map(|i| far[i as usize]))).collect();
        assert!(cover_cuts(&far, &tris, &planes, &|_| false, 3f64.sqrt(), CLIP).lines.is_empty());
        // The gap is a fraction of the extent: at 8 mm the panel covers a ceiling of a 2 m scene
        // (gap 1 cm), at 12 mm it does not.
        for (drop, covers) in [(8e-3, true), (12e-3, false)] {
            let moved: Vec<DVec3> =
                positions.iter().map(|p| if p.y < 1.0 { DVec3::new(p.x, 1.0 - drop, p.z) } else { *p }).collect();
            let planes: Vec<Plane> = tris.iter().map(|t| plane_of(t.v.map(|i| moved[i as usize]))).collect();
            assert_eq!(!cover_cuts(&moved, &tris, &planes, &|_| false, 2.0, CLIP).lines.is_empty(), covers, "{drop}");
        }
    }

    /// A two-sided sheet facing up, and under it a panel facing down (its back toward the sheet's
    /// back): the sheet's underside is covered, whatever the signs of the two normals; one-sided,
    /// the sheet's underside does not radiate and nothing is cut.
    #[test]
    fn a_two_sided_sheet_is_covered_from_behind() {
        let y = 1.0 - 1e-3;
        let positions = vec![
            DVec3::new(0.0, 1.0, 0.0),
            DVec3::new(1.0, 1.0, 1.0),
            DVec3::new(1.0, 1.0, 0.0),
            DVec3::new(0.0, 1.0, 1.0),
            DVec3::new(0.3, y, 0.3),
            DVec3::new(0.7, y, 0.3),
            DVec3::new(0.7, y, 0.7),
            DVec3::new(0.3, y, 0.7),
        ];
        let tri = |v: [u32; 3], surface: u32| Tri::new(v, [glam::Vec3::ZERO; 3], surface, [[glam::Vec2::ZERO; 3]; 2]);
        let tris = vec![tri([0, 1, 2], 0), tri([0, 3, 1], 0), tri([4, 5, 6], 1), tri([4, 6, 7], 1)];
        let planes: Vec<Plane> = tris.iter().map(|t| plane_of(t.v.map(|i| positions[i as usize]))).collect();
        assert!(planes[..2].iter().all(|p| p.n.y > 0.99) && planes[2..].iter().all(|p| p.n.y < -0.99));
        let sheet_two_sided = |t: &Tri| t.surface == 0;
        let cuts = cover_cuts(&positions, &tris, &planes, &sheet_two_sided, 3f64.sqrt(), CLIP);
        assert_eq!(cuts.lines.len(), 4, "{:?}", cuts.lines);
        assert!(cuts.segments[0].len() + cuts.segments[1].len() >= 4);
        assert!(cover_cuts(&positions, &tris, &planes, &|_| false, 3f64.sqrt(), CLIP).lines.is_empty());
    }
}
