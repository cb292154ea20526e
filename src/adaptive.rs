//! Adaptive meshing: fine elements only where light changes sharply.
//!
//! A uniform mesh wastes elements where light is flat and is too coarse at shadow edges and near
//! lights (RADIOSITY.md §3, §8: "the mesh, not the hemicube, limits a well-built shooter"). Here the
//! mesh starts at a fraction of the element budget; each round shoots the emitters only (the direct
//! light, which carries the sharp features), then bisects the elements whose radiosity differs from
//! an edge neighbour's by more than a contrast tolerance — Lightscape's "subdivision contrast" —
//! biggest jumps first, within the budget. Bisection is conforming, so no T-vertex cracks or leaks
//! appear in the picture. Only the direct pass is repeated per round (a few dozen hemicubes); the
//! expensive indirect shooting happens once, on the final mesh.

use crate::mesh::{Mesh, MeshSettings};
use crate::scene::Scene;
use crate::solver::{Solver, SolverSettings};

/// How to refine.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdaptiveSettings {
    /// Refinement rounds at most.
    pub rounds: usize,
    /// Neighbours whose direct radiosity differs by more than this fraction of the larger are split.
    pub contrast: f64,
    /// The first mesh gets this fraction of the element budget.
    pub initial_fraction: f64,
}

impl Default for AdaptiveSettings {
    fn default() -> Self {
        AdaptiveSettings { rounds: 6, contrast: 0.2, initial_fraction: 0.25 }
    }
}

/// What refinement did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AdaptiveStats {
    pub rounds: usize,
    pub initial_elements: usize,
    pub final_elements: usize,
    /// Emitter shots spent on direct-light passes.
    pub direct_shots: u64,
}

/// Radiosity after shooting each emitting patch once (the direct light), on `mesh`.
fn direct_light(mesh: &Mesh, settings: &SolverSettings, shots: &mut u64) -> Vec<crate::color::Rgb> {
    let mut solver = Solver::new(mesh, settings.clone());
    let emitters: Vec<usize> = (0..mesh.patches.len())
        .filter(|&p| {
            let first = mesh.patch_elements[mesh.patches[p].first as usize] as usize;
            mesh.elements[first].emission.max_channel() > 0.0
        })
        .collect();
    for p in emitters {
        // Never interrupted: the closure always says no.
        if solver.shoot(p, &|| false).is_ok() {
            *shots += 1;
        }
    }
    solver.radiosity().to_vec()
}

/// Elements to split: both sides of every neighbour pair whose contrast exceeds the tolerance,
/// strongest first, as many as `room` more elements allow.
fn mark(mesh: &Mesh, b: &[crate::color::Rgb], contrast: f64, min_area: f64, room: usize) -> Vec<bool> {
    let lum: Vec<f64> = mesh.elements.iter().zip(b).map(|(e, v)| (*v - e.emission).luminance().max(0.0)).collect();
    let area: f64 = mesh.elements.iter().map(|e| e.area).sum();
    let mean = mesh.elements.iter().zip(&lum).map(|(e, l)| e.area * l).sum::<f64>() / area.max(1e-300);
    // Differences among the darkest elements do not show: ignore jumps below 2 % of the mean.
    let floor = 0.02 * mean;
    let mut candidates: Vec<(f64, u32)> = Vec::new();
    for (a, c) in mesh.edge_neighbours() {
        let (ia, ic) = (a as usize, c as usize);
        if mesh.buried.get(ia).copied().unwrap_or(false) || mesh.buried.get(ic).copied().unwrap_or(false) {
            continue;
        }
        let (la, lc) = (lum[ia], lum[ic]);
        let hi = la.max(lc);
        if hi <= floor {
            continue;
        }
        let k = (la - lc).abs() / hi;
        if k > contrast {
            for e in [a, c] {
                if mesh.elements[e as usize].area > min_area {
                    candidates.push((k * mesh.elements[e as usize].area, e));
                }
            }
        }
    }
    candidates.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
    let mut marked = vec![false; mesh.elements.len()];
    // Each split adds an element, and keeping the mesh conforming about as many again.
    for (_, e) in candidates.into_iter().take(room / 2) {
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
    let mut stats = AdaptiveStats { initial_elements: current.elements.len(), ..AdaptiveStats::default() };
    let min_area = current.elements.iter().map(|e| e.area).fold(f64::INFINITY, f64::min) / 64.0;
    for _ in 0..adapt.rounds {
        let room = budget.saturating_sub(current.elements.len());
        if room < 2 {
            break;
        }
        let b = direct_light(&current, solver, &mut stats.direct_shots);
        let marked = mark(&current, &b, adapt.contrast, min_area, room);
        if !marked.iter().any(|&m| m) {
            break;
        }
        let next = current.refined(&marked);
        if next.elements.len() > budget {
            break;
        }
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
    }
}
