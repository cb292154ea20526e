//! Adaptive meshing: fine elements only where the picture needs them.
//!
//! A uniform mesh wastes elements where light is flat and is too coarse at shadow edges, contacts
//! and near lights (RADIOSITY.md §3, §8: "the mesh, not the hemicube, limits a well-built shooter").
//! Here the mesh starts at a fraction of the element budget; each round solves it roughly (to
//! [`AdaptiveSettings::round_threshold`] unshot: the direct light and the first bounces, which carry
//! the sharp features), estimates per element the error of the Gouraud picture (see [`mark`]), and
//! bisects the worst elements, within the budget. Bisection is conforming (Rivara), so no T-vertex
//! cracks or leaks appear in the picture; shooting patches that grow are split into the subtrees
//! below their root, so they keep the size they started with. The full solve runs once, on the
//! final mesh, best at [`ADAPTIVE_HEMICUBE`].
//!
//! Measured on the Cornell box (`hemirad render --width 256 --height 256`, image error off the
//! light against the path-traced reference): see the README's accuracy section.

use crate::color::Rgb;
use crate::mesh::{Mesh, MeshSettings};
use crate::scene::Scene;
use crate::solver::{CancelToken, Quiet, Solver, SolverSettings};

/// Hemicube resolution `hemirad render --adaptive` uses unless told otherwise. Refinement makes
/// elements down to a quarter of the area of the uniform mesh's at the same error, and a receiver
/// smaller than a hemicube pixel's footprint gets none or a whole pixel of each shot: at R = 128
/// the adaptive Cornell box stops improving at 1.63 % off the light (5 546 and 7 961 elements),
/// at R = 256 it reaches 1.48 % with 4 902 (README, adaptive meshing).
pub const ADAPTIVE_HEMICUBE: usize = 256;

/// How to refine.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdaptiveSettings {
    /// Refinement rounds at most.
    pub rounds: usize,
    /// The first mesh gets this fraction of the element budget.
    pub initial_fraction: f64,
    /// Each round marks at most this fraction of the elements (each mark adds one to two).
    pub growth: f64,
    /// Each round's rough solve stops at this fraction of the emitted power unshot.
    pub round_threshold: f64,
    /// Rounds stop once less than this fraction of the budget is left.
    pub min_room: f64,
}

impl Default for AdaptiveSettings {
    fn default() -> Self {
        AdaptiveSettings { rounds: 8, initial_fraction: 0.35, growth: 0.25, round_threshold: 0.2, min_room: 0.02 }
    }
}

/// What refinement did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AdaptiveStats {
    pub rounds: usize,
    pub initial_elements: usize,
    pub final_elements: usize,
    /// Shots spent on the rounds' rough solves.
    pub round_shots: u64,
}

/// Display radiosity (W/m², with the ambient term) after a solve of `mesh` to `threshold` unshot.
fn rough_solution(mesh: &Mesh, settings: &SolverSettings, threshold: f64, shots: &mut u64) -> Vec<Rgb> {
    let settings = SolverSettings {
        threshold: threshold.max(settings.threshold),
        max_shots: None,
        time_limit: None,
        ..settings.clone()
    };
    let mut solver = Solver::new(mesh, settings);
    solver.run(&CancelToken::new(), &mut Quiet);
    *shots += solver.progress().shots;
    solver.display_radiosity()
}

/// The `take` elements with the largest estimated picture error, as flags.
///
/// The picture shades element `e` linearly between its corner values `c_k` ([`Mesh::corner_values`]),
/// so it shows the mean `(c_0 + c_1 + c_2)/3` where the solve found `B_e`. Their difference is zero
/// wherever radiosity is linear across the element (a smooth ramp needs no refinement) and large at
/// shadow edges, contact darkening and the dark ring around a light, where one constant per element
/// cannot follow; `|Δ|² A_e` (RGB, W²/m²) is the element's share of the picture's squared L2 error.
/// Emitters (constant), buried elements (never seen) and elements already below `min_area` m² are
/// left alone.
fn mark(mesh: &Mesh, b: &[Rgb], min_area: f64, take: usize) -> Vec<bool> {
    let corner = mesh.corner_values(b);
    let mut candidates: Vec<(f64, u32)> = Vec::new();
    for (e, el) in mesh.elements.iter().enumerate() {
        if mesh.buried.get(e).copied().unwrap_or(false) || el.emission.max_channel() > 0.0 || el.area <= min_area {
            continue;
        }
        let shown = (0..3).fold(Rgb::ZERO, |a, k| a + corner[mesh.corner_group[3 * e + k] as usize]) / 3.0;
        let d = shown - b[e];
        let err = (d.r * d.r + d.g * d.g + d.b * d.b) * el.area;
        if err > 0.0 && err.is_finite() {
            candidates.push((err, e as u32));
        }
    }
    candidates.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
    let mut marked = vec![false; mesh.elements.len()];
    for (_, e) in candidates.into_iter().take(take) {
        marked[e as usize] = true;
    }
    marked
}

/// Meshes `scene` adaptively within `mesh.max_elements` (see the module docs).
pub fn build(
    scene: &Scene,
    mesh: &MeshSettings,
    solver: &SolverSettings,
    adapt: &AdaptiveSettings,
) -> (Mesh, AdaptiveStats) {
    let budget = mesh.max_elements;
    let start = MeshSettings {
        max_elements: ((budget as f64 * adapt.initial_fraction) as usize).max(1),
        // Keep shooting patches the size they would have on the full uniform mesh.
        elements_per_patch: ((mesh.elements_per_patch as f64 * adapt.initial_fraction).round() as usize).max(1),
        contacts: mesh.contacts,
    };
    let mut current = Mesh::build(scene, &start);
    // Patches split as they grow, so they stay the size they started at (in elements).
    let patch_cap = start.elements_per_patch;
    let mut stats = AdaptiveStats { initial_elements: current.elements.len(), ..AdaptiveStats::default() };
    let min_area = current.elements.iter().map(|e| e.area).fold(f64::INFINITY, f64::min) / 64.0;
    for _ in 0..adapt.rounds {
        let room = budget.saturating_sub(current.elements.len());
        if room < 2 || (room as f64) < adapt.min_room * budget as f64 {
            break;
        }
        let b = rough_solution(&current, solver, adapt.round_threshold, &mut stats.round_shots);
        // A split adds an element, and keeping the mesh conforming up to about as many again: if
        // the marks overshoot the budget, try half as many.
        let mut take = ((current.elements.len() as f64 * adapt.growth) as usize).min(room / 2).max(1);
        let mut next = None;
        while take >= 1 {
            let marked = mark(&current, &b, min_area, take);
            if !marked.iter().any(|&m| m) {
                break;
            }
            let refined = current.refined(&marked, patch_cap);
            if refined.elements.len() <= budget {
                next = Some(refined);
                break;
            }
            take /= 2;
        }
        let Some(next) = next else { break };
        current = next;
        stats.rounds += 1;
    }
    stats.final_elements = current.elements.len();
    (current, stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::color::{Radiance, Rgb};
    use crate::scene::Material;
    use glam::Vec3;

    fn floor_extremes(mesh: &Mesh) -> (f64, f64) {
        mesh.elements
            .iter()
            .filter(|e| e.surface == 0)
            .fold((f64::INFINITY, 0.0f64), |(a, b), e| (a.min(e.area), b.max(e.area)))
    }

    /// A floor under a small lamp with a blocker: refinement must go to the shadow's edge, not the
    /// flat parts, and stay within the budget.
    #[test]
    fn refines_at_shadow_edges_within_budget() {
        let mut s = Scene::new();
        let grey = s.add_material(Material {
            source: None,
            reflectance: Rgb::splat(0.5),
            emission: Radiance::default(),
            double_sided: false,
            textures: Default::default(),
        });
        let lamp = s.add_material(Material {
            source: None,
            reflectance: Rgb::ZERO,
            emission: Radiance(Rgb::splat(10.0)),
            double_sided: false,
            textures: Default::default(),
        });
        let quad = |s: &mut Scene, m, o: Vec3, u: Vec3, v: Vec3| {
            s.add_surface("q", m, vec![o, o + u, o + u + v, o + v], vec![[0, 1, 2], [0, 2, 3]]).unwrap();
        };
        quad(&mut s, grey, Vec3::new(-2.0, 0.0, -2.0), Vec3::Z * 4.0, Vec3::X * 4.0); // floor, up
        quad(&mut s, lamp, Vec3::new(-0.1, 2.0, -0.1), Vec3::X * 0.2, Vec3::Z * 0.2); // lamp, down
        quad(&mut s, grey, Vec3::new(-0.5, 1.0, -0.5), Vec3::X, Vec3::Z); // blocker, facing down
        let settings = SolverSettings { hemicube: 64, ..SolverSettings::default() };
        let (mesh, stats) = build(&s, &MeshSettings::new(4000), &settings, &AdaptiveSettings::default());
        assert!(stats.rounds >= 2, "{stats:?}");
        assert!(mesh.elements.len() <= 4000);
        assert!(mesh.elements.len() > stats.initial_elements);
        // Elements are densest along the shadow's edge (|x| or |z| ≈ 1): count per unit floor area
        // in a band around it against the rest of the floor.
        let in_band = |e: &&crate::mesh::Element| (e.centroid.x.abs().max(e.centroid.z.abs()) - 1.0).abs() < 0.25;
        let (band, rest): (Vec<&crate::mesh::Element>, Vec<&crate::mesh::Element>) =
            mesh.elements.iter().filter(|e| e.surface == 0).partition(in_band);
        let area = |v: &[&crate::mesh::Element]| v.iter().map(|e| e.area).sum::<f64>();
        let density = |v: &[&crate::mesh::Element]| v.len() as f64 / area(v);
        assert!(density(&band) > 1.4 * density(&rest), "{} vs {}", density(&band), density(&rest));
        let (lo, hi) = floor_extremes(&mesh);
        assert!(hi / lo >= 4.0, "the floor stayed uniform: {lo} … {hi}");
        // Patches split as they grow: none holds more elements than it started with.
        let cap = (crate::mesh::DEFAULT_ELEMENTS_PER_PATCH as f64 * AdaptiveSettings::default().initial_fraction)
            .round() as u32;
        assert!(mesh.patches.iter().all(|p| p.count <= cap), "{:?}", mesh.patches.iter().map(|p| p.count).max());
        // Conforming within each surface: no T-vertices.
        for (si, _) in s.surfaces.iter().enumerate() {
            let faces: Vec<[u32; 3]> = mesh
                .elements
                .iter()
                .filter(|e| e.surface as usize == si)
                .map(|e| mesh.faces[e.face as usize].v)
                .collect();
            assert!(!faces.is_empty(), "surface {si} has no elements");
            crate::mesh::refine::tests::assert_conforming(&mesh.positions, &faces);
        }
    }
}
