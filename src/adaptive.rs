//! Adaptive meshing: fine elements only where the picture needs them.
//!
//! A uniform mesh wastes elements where light is flat and is too coarse at shadow edges, contacts
//! and near lights (docs/references.md §3: the mesh, not the hemicube, limits a well-built shooter).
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

use crate::cancel::{CancelToken, Interrupted};
use crate::color::Radiosity;
use crate::mesh::MeshSettings;
use crate::model::Model;
use crate::settings::Settings;
use crate::solver::{Observer, Solver, StopReason};
use std::sync::Arc;
use std::time::Instant;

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

impl AdaptiveSettings {
    /// The starting mesh for `uniform` (the settings a uniform mesh of the whole budget would use):
    /// [`AdaptiveSettings::initial_fraction`] of the budget, with shooting patches the size (in
    /// area) they would have on the full uniform mesh.
    pub fn start(&self, uniform: &MeshSettings) -> MeshSettings {
        MeshSettings {
            max_elements: ((uniform.max_elements as f64 * self.initial_fraction) as usize).max(1),
            elements_per_patch: ((uniform.elements_per_patch as f64 * self.initial_fraction).round() as usize).max(1),
            // From version 5 refinement finds the penumbrae itself: their lines on the coarse
            // start took the budget it needed elsewhere (README, "Accuracy").
            penumbrae: uniform.penumbrae && !uniform.robust_cuts,
            ..*uniform
        }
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

/// The model refinement ended on, and whether cancellation or the time limit cut it short.
pub struct Refined {
    pub model: Arc<Model>,
    pub stats: AdaptiveStats,
    pub interrupted: bool,
}

/// Display radiosity (W/m², with the ambient term) after a rough solve of `model` to
/// `threshold` unshot, or `Err` when cancelled or out of time.
fn rough_solution(
    model: &Model,
    settings: &Settings,
    threshold: f64,
    cancel: &CancelToken,
    deadline: Option<Instant>,
    observer: &mut dyn Observer,
    shots: &mut u64,
) -> Result<Vec<Radiosity>, Interrupted> {
    let mut solver_settings = settings.solver();
    solver_settings.threshold = threshold.max(solver_settings.threshold);
    solver_settings.max_shots = None;
    solver_settings.time_limit = deadline.map(|d| d.saturating_duration_since(Instant::now()));
    let mut solver = Solver::new(model, solver_settings);
    let stop = solver.run(cancel, observer);
    *shots += solver.progress().shots;
    match stop {
        StopReason::Cancelled | StopReason::TimeLimit => Err(Interrupted),
        _ => Ok(solver.display_radiosity()),
    }
}

/// The `take` elements with the largest estimated picture error, as flags.
///
/// The picture shades element `e` linearly between its corner values `c_k`
/// ([`Model::corner_values`]), so it shows the mean `(c_0 + c_1 + c_2)/3` where the solve found
/// `B_e`. Their difference is zero wherever radiosity is linear across the element (a smooth ramp
/// needs no refinement) and large at shadow edges, contact darkening and the dark ring around a
/// light, where one constant per element cannot follow; `|Δ|² A_e` (RGB, W²/m²) is the element's
/// share of the picture's squared L2 error. Emitters (constant), buried elements (never seen) and
/// elements already below `min_area` m² are left alone.
fn mark(model: &Model, b: &[Radiosity], min_area: f64, take: usize) -> Vec<bool> {
    let mesh = &model.mesh;
    let corner = model.corner_values(b);
    let mut candidates: Vec<(f64, u32)> = Vec::new();
    for (e, el) in mesh.elements.iter().enumerate() {
        if model.accel.buried()[e] || el.emission.max_channel() > 0.0 || el.area <= min_area {
            continue;
        }
        let shown = (0..3).fold(Radiosity::ZERO, |a, k| a + corner[mesh.corner_group[3 * e + k] as usize]) / 3.0;
        let d = (shown - b[e]).0;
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

/// Refines `start` (a model meshed with [`AdaptiveSettings::start`] of the job's settings) within
/// the job's element budget (see the module docs). The rounds' rough solves run under `cancel`
/// and `deadline` and are shown to `observer`, after [`Observer::on_model`] for each round's
/// model; an interruption ends refinement with the model reached so far.
pub fn refine(
    start: &Arc<Model>,
    settings: &Settings,
    adapt: &AdaptiveSettings,
    cancel: &CancelToken,
    deadline: Option<Instant>,
    observer: &mut dyn Observer,
) -> Refined {
    let budget = settings.element_budget();
    // Patches split as they grow, so they stay the size they started at (in elements).
    let uniform = settings.uniform_mesh();
    let patch_cap = adapt.start(&uniform).elements_per_patch;
    let mut current = start.clone();
    let mut stats = AdaptiveStats { initial_elements: current.mesh.elements.len(), ..AdaptiveStats::default() };
    let min_area = current.mesh.elements.iter().map(|e| e.area).fold(f64::INFINITY, f64::min) / 64.0;
    let interrupted = || cancel.is_cancelled() || deadline.is_some_and(|d| Instant::now() >= d);
    let mut cut_short = false;
    for _ in 0..adapt.rounds {
        let room = budget.saturating_sub(current.mesh.elements.len());
        if room < 2 || (room as f64) < adapt.min_room * budget as f64 {
            break;
        }
        observer.on_model(&current);
        let Ok(b) = rough_solution(
            &current,
            settings,
            adapt.round_threshold,
            cancel,
            deadline,
            observer,
            &mut stats.round_shots,
        ) else {
            cut_short = true;
            break;
        };
        match refine_once(&current, &b, min_area, patch_cap, budget, adapt, &interrupted) {
            Ok(Some(next)) => {
                current = Arc::new(next);
                stats.rounds += 1;
            }
            Ok(None) => break,
            Err(Interrupted) => {
                cut_short = true;
                break;
            }
        }
    }
    stats.final_elements = current.mesh.elements.len();
    Refined { model: current, stats, interrupted: cut_short }
}

/// One round's refinement of `model` after its rough solve `b`: the worst elements bisected, as
/// many as fit the budget. A split adds an element, and keeping the mesh conforming up to about as
/// many again: if the marks overshoot the budget, half as many are tried. `None` when nothing is
/// worth splitting or nothing fits.
fn refine_once(
    model: &Model,
    b: &[Radiosity],
    min_area: f64,
    patch_cap: usize,
    budget: usize,
    adapt: &AdaptiveSettings,
    interrupted: crate::cancel::Interrupt<'_>,
) -> Result<Option<Model>, Interrupted> {
    let elements = model.mesh.elements.len();
    let room = budget.saturating_sub(elements);
    let mut take = ((elements as f64 * adapt.growth) as usize).min(room / 2).max(1);
    while take >= 1 {
        let marked = mark(model, b, min_area, take);
        if !marked.iter().any(|&m| m) {
            return Ok(None);
        }
        let refined = model.mesh.refined(&marked, patch_cap);
        if refined.elements.len() <= budget {
            return Model::new(refined, model.lights.clone(), interrupted).map(Some);
        }
        if interrupted() {
            return Err(Interrupted);
        }
        take /= 2;
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::color::{Radiance, Rgb};
    use crate::mesh::Mesh;
    use crate::scene::{Material, Scene};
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
        let settings = Settings { elements: Some(4000), hemicube: Some(64), adaptive: true, ..Settings::default() };
        let adapt = AdaptiveSettings::default();
        let start = Model::of(&s, &adapt.start(&MeshSettings::new(4000)));
        let refined = refine(&Arc::new(start), &settings, &adapt, &CancelToken::new(), None, &mut crate::solver::Quiet);
        assert!(!refined.interrupted);
        let (mesh, stats) = (&refined.model.mesh, refined.stats);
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
        let (lo, hi) = floor_extremes(mesh);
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

    /// Refining the same model twice gives the same mesh, down to the order the hemicube draws it
    /// in (which decides depth ties): adaptive solves are as repeatable as uniform ones.
    #[test]
    fn refinement_is_repeatable() {
        let scene = crate::scene::load_slice(
            crate::DEFAULT_SCENE,
            &crate::scene::NoExternal,
            "cornell.gltf",
            &crate::scene::ImportLimits::default(),
        )
        .unwrap();
        let settings = Settings { elements: Some(1500), hemicube: Some(64), adaptive: true, ..Settings::default() };
        let adapt = AdaptiveSettings { rounds: 3, ..AdaptiveSettings::default() };
        let start = Arc::new(Model::of(&scene, &adapt.start(&MeshSettings::new(1500))));
        let run = || refine(&start, &settings, &adapt, &CancelToken::new(), None, &mut crate::solver::Quiet).model;
        let (a, b) = (run(), run());
        assert!(a.mesh.elements.len() > start.mesh.elements.len());
        let tags = |m: &Model| m.mesh.refinement().iter().map(|t| t.tag).collect::<Vec<_>>();
        assert_eq!(tags(&a), tags(&b));
        assert_eq!(a.accel.draw.tris, b.accel.draw.tris);
    }
}
