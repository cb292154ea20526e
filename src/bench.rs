//! Speed against error: the cases the `hemirad-bench` binary runs and how each one's error is measured.
//!
//! Every error comes from an answer that does not share the hemicube's mistakes:
//!
//! * `parallel`, `perpendicular` — unit plates, an emitter (radiance 1, ρ = 0) and a receiver
//!   (ρ = 0.5): each receiver element's exact radiosity is `ρ π F(centroid → emitter)` by Lambert's
//!   contour integral, its surface mean `ρ π F₁₂` by Howell's closed forms.
//! * `sphere` — a closed sphere with a glowing cap: `B_i = E_i + ρ Ē / (1 − ρ)` (docs/references.md §4.4).
//! * `box` — a closed box, uniform ρ = 0.9: energy balance gives the area mean `Ē / (1 − ρ)`.
//! * `cornell` — the independent [`crate::reference`] solver on the same mesh (element and surface
//!   error), and a converged path-traced image when one is at hand (image error).
//!
//! "Element error" is the area-weighted relative RMS of element radiosity; "surface error" is the
//! largest relative error of a surface's mean radiosity. Both use the displayed radiosity (with the
//! ambient estimate of light not yet shot), which is what a user sees.

use crate::analytic::{parallel_rectangles, perpendicular_rectangles, point_to_polygon};
use crate::cancel::CancelToken;
use crate::color::{Radiance, Radiosity, Rgb};
use crate::formfactor::FormFactors;
use crate::mesh::{Mesh, MeshSettings};
use crate::model::Model;
use crate::scene::{Material, Scene};
use crate::solver::{Observer, Solver, SolverSettings};
use glam::{DVec3, Vec3};
use std::f64::consts::PI;
use std::time::Instant;

/// The scenes a benchmark can run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CaseScene {
    Parallel,
    Perpendicular,
    Sphere,
    Box,
    Cornell,
}

impl CaseScene {
    pub fn name(self) -> &'static str {
        match self {
            CaseScene::Parallel => "parallel",
            CaseScene::Perpendicular => "perpendicular",
            CaseScene::Sphere => "sphere",
            CaseScene::Box => "box",
            CaseScene::Cornell => "cornell",
        }
    }

    /// Builds the scene (the Cornell box is the built-in one).
    pub fn build(self) -> Scene {
        match self {
            CaseScene::Parallel | CaseScene::Perpendicular => plates(self == CaseScene::Perpendicular),
            CaseScene::Sphere => sphere(),
            CaseScene::Box => closed_box(),
            CaseScene::Cornell => {
                // The built-in scene is valid by construction (a test loads it); an error here would
                // be a build defect, reported as an empty scene rather than a panic.
                crate::scene::load_slice(
                    crate::DEFAULT_SCENE,
                    &crate::scene::NoExternal,
                    crate::DEFAULT_SCENE_NAME,
                    &Default::default(),
                )
                .unwrap_or_default()
            }
        }
    }
}

fn mat(s: &mut Scene, rho: f64, radiance: f64) -> usize {
    s.add_material(Material {
        source: None,
        reflectance: Rgb::splat(rho),
        emission: Radiance(Rgb::splat(radiance)),
        double_sided: false,
        textures: Default::default(),
    })
}

fn quad(s: &mut Scene, name: &str, m: usize, o: Vec3, u: Vec3, v: Vec3) {
    // Quads built here always have in-range indices.
    let _ = s.add_surface(name, m, vec![o, o + u, o + u + v, o + v], vec![[0, 1, 2], [0, 2, 3]]);
}

/// Reflectance of the plates' receiver.
const PLATE_RHO: f64 = 0.5;

fn plates(perpendicular: bool) -> Scene {
    let mut s = Scene::new();
    let light = mat(&mut s, 0.0, 1.0);
    let grey = mat(&mut s, PLATE_RHO, 0.0);
    quad(&mut s, "emitter", light, Vec3::ZERO, Vec3::X, Vec3::Y);
    if perpendicular {
        quad(&mut s, "receiver", grey, Vec3::Y, Vec3::X, Vec3::Z);
    } else {
        quad(&mut s, "receiver", grey, Vec3::Z, Vec3::Y, Vec3::X);
    }
    s
}

const SPHERE_RHO: f64 = 0.5;

fn sphere() -> Scene {
    let (p, tris) = icosphere(4);
    let mut s = Scene::new();
    let light = mat(&mut s, SPHERE_RHO, 1.0);
    let wall = mat(&mut s, SPHERE_RHO, 0.0);
    let (cap, rest): (Vec<[u32; 3]>, Vec<[u32; 3]>) =
        tris.iter().partition(|t| t.iter().map(|&i| p[i as usize].y).sum::<f32>() / 3.0 > 0.8);
    let _ = s.add_surface("cap", light, p.clone(), cap);
    let _ = s.add_surface("wall", wall, p, rest);
    s
}

/// Unit icosphere with `levels` subdivisions (20 × 4^levels triangles), triangles facing the centre.
pub fn icosphere(levels: u32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let t = (1.0 + 5f32.sqrt()) / 2.0;
    let mut p: Vec<Vec3> = [
        (-1.0, t, 0.0),
        (1.0, t, 0.0),
        (-1.0, -t, 0.0),
        (1.0, -t, 0.0),
        (0.0, -1.0, t),
        (0.0, 1.0, t),
        (0.0, -1.0, -t),
        (0.0, 1.0, -t),
        (t, 0.0, -1.0),
        (t, 0.0, 1.0),
        (-t, 0.0, -1.0),
        (-t, 0.0, 1.0),
    ]
    .iter()
    .map(|&(x, y, z)| Vec3::new(x, y, z).normalize())
    .collect();
    let mut f: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..levels {
        let mut mid = std::collections::HashMap::new();
        let mut next = Vec::with_capacity(f.len() * 4);
        let mut m = |a: u32, b: u32, p: &mut Vec<Vec3>| {
            *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                p.push(((p[a as usize] + p[b as usize]) * 0.5).normalize());
                (p.len() - 1) as u32
            })
        };
        for [a, b, c] in f {
            let (ab, bc, ca) = (m(a, b, &mut p), m(b, c, &mut p), m(c, a, &mut p));
            next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        f = next;
    }
    (p, f.into_iter().map(|[a, b, c]| [a, c, b]).collect())
}

const BOX_RHO: f64 = 0.9;

fn closed_box() -> Scene {
    let mut s = Scene::new();
    let wall = mat(&mut s, BOX_RHO, 0.0);
    let light = mat(&mut s, BOX_RHO, 1.0);
    let (x, y, z) = (Vec3::X, Vec3::Y * 0.8, Vec3::Z * 1.2);
    let o = Vec3::ZERO;
    for (k, (orig, u, v)) in
        [(o, y, z), (o + x, z, y), (o, z, x), (o + y, x, z), (o, x, y), (o + z, y, x)].into_iter().enumerate()
    {
        quad(&mut s, &format!("face{k}"), if k == 3 { light } else { wall }, orig, u, v);
    }
    s
}

/// One benchmark configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Case {
    pub scene: CaseScene,
    pub elements: usize,
    pub patch_elements: usize,
    pub hemicube: usize,
    /// Solve down to this unshot fraction (checkpoints above it are recorded on the way).
    pub threshold: f64,
    /// Instead of a threshold, stop after this many shots (for cost-per-shot scaling).
    pub max_shots: Option<u64>,
    /// Random hemicube rotation and eye placement.
    pub randomize: bool,
    pub form_factors: FormFactors,
    /// Overshooting factor (`None`: automatic).
    pub overshoot: Option<f64>,
}

/// The state of a run as it passes an unshot fraction.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    pub unshot: f64,
    pub shots: u64,
    pub seconds: f64,
    /// Displayed radiosity (with ambient) at that moment, W/m² per element.
    pub radiosity: Vec<Radiosity>,
}

struct Recorder {
    marks: Vec<f64>,
    next: usize,
    start: Instant,
    out: Vec<Checkpoint>,
}

impl Observer for Recorder {
    fn on_shot(&mut self, s: &Solver<'_>) {
        let p = s.progress();
        while self.next < self.marks.len() && p.unshot_fraction <= self.marks[self.next] {
            self.out.push(Checkpoint {
                unshot: self.marks[self.next],
                shots: p.shots,
                seconds: self.start.elapsed().as_secs_f64(),
                radiosity: s.display_radiosity(),
            });
            self.next += 1;
        }
    }
}

/// A finished run: its model and checkpoints (the last one is the final state).
pub struct Run {
    pub model: Model,
    pub checkpoints: Vec<Checkpoint>,
    pub shots: u64,
    pub solve_seconds: f64,
    pub mesh_seconds: f64,
}

/// Unshot fractions at which a run records its state.
pub const CHECKPOINTS: [f64; 5] = [1e-1, 3e-2, 1e-2, 3e-3, 1e-3];

/// Meshes and solves one case, recording checkpoints at [`CHECKPOINTS`] down to the threshold.
pub fn run(case: &Case, scene: &Scene) -> Run {
    let t = Instant::now();
    let model =
        Model::of(scene, &MeshSettings { elements_per_patch: case.patch_elements, ..MeshSettings::new(case.elements) });
    let mesh_seconds = t.elapsed().as_secs_f64();
    let settings = SolverSettings {
        hemicube: case.hemicube,
        threshold: case.threshold,
        max_shots: case.max_shots,
        time_limit: None,
        randomize: case.randomize,
        seed: 0,
        form_factors: case.form_factors,
        overshoot: case.overshoot,
        weak_shot: crate::solver::DEFAULT_WEAK_SHOT,
        ..SolverSettings::default()
    };
    // The solver's set-up (its hemicube tables, the near-field index) is part of the solve's time.
    let start = Instant::now();
    let mut solver = Solver::new(&model, settings);
    let marks: Vec<f64> = CHECKPOINTS.iter().copied().filter(|&m| m > case.threshold * (1.0 + 1e-9)).collect();
    let mut rec = Recorder { marks, next: 0, start, out: Vec::new() };
    solver.run(&CancelToken::new(), &mut rec);
    let solve_seconds = rec.start.elapsed().as_secs_f64();
    let p = solver.progress();
    let mut checkpoints = rec.out;
    checkpoints.push(Checkpoint {
        unshot: p.unshot_fraction,
        shots: p.shots,
        seconds: solve_seconds,
        radiosity: solver.display_radiosity(),
    });
    drop(solver);
    Run { model, checkpoints, shots: p.shots, solve_seconds, mesh_seconds }
}

/// Errors of one state against its independent answer; `None` where that kind does not apply.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Errors {
    pub element: Option<f64>,
    pub surface: Option<f64>,
    pub image_all: Option<f64>,
    pub image_unlit: Option<f64>,
}

/// Element and surface errors of `b` on an analytic case (`None` for the Cornell box, which needs
/// the reference solver).
pub fn analytic_errors(scene: CaseScene, mesh: &Mesh, b: &[Radiosity]) -> Errors {
    let b: Vec<Rgb> = b.iter().map(|v| v.0).collect();
    match scene {
        CaseScene::Parallel | CaseScene::Perpendicular => {
            let emitter: Vec<DVec3> = [Vec3::ZERO, Vec3::X, Vec3::X + Vec3::Y, Vec3::Y].map(|v| v.as_dvec3()).to_vec();
            let (mut num, mut den, mut sum, mut area) = (0.0, 0.0, 0.0, 0.0);
            for (e, v) in mesh.elements.iter().zip(&b) {
                if e.surface != 1 {
                    continue;
                }
                let exact = PLATE_RHO * PI * point_to_polygon(e.centroid, e.normal, &emitter);
                num += e.area * (v.r - exact).powi(2);
                den += e.area * exact * exact;
                sum += e.area * v.r;
                area += e.area;
            }
            let f = if scene == CaseScene::Parallel {
                parallel_rectangles(1.0, 1.0, 1.0)
            } else {
                perpendicular_rectangles(1.0, 1.0, 1.0)
            };
            let exact_mean = PLATE_RHO * PI * f;
            Errors {
                element: Some((num / den).sqrt()),
                surface: Some((sum / area / exact_mean - 1.0).abs()),
                ..Errors::default()
            }
        }
        CaseScene::Sphere => {
            let total: f64 = mesh.elements.iter().map(|e| e.area).sum();
            let e_bar = mesh.elements.iter().map(|e| e.emission.0.r * e.area).sum::<f64>() / total;
            let exact = |e: &crate::mesh::Element| e.emission.0.r + SPHERE_RHO * e_bar / (1.0 - SPHERE_RHO);
            let (mut num, mut den) = (0.0, 0.0);
            let mut worst: f64 = 0.0;
            for s in 0..mesh.surfaces.len() {
                let (mut a, mut w, mut x) = (0.0, 0.0, 0.0);
                for (e, v) in mesh.elements.iter().zip(&b) {
                    if e.surface as usize == s {
                        a += e.area * v.r;
                        x += e.area * exact(e);
                        w += e.area;
                    }
                }
                if w > 0.0 {
                    worst = worst.max((a / x - 1.0).abs());
                }
            }
            for (e, v) in mesh.elements.iter().zip(&b) {
                num += e.area * (v.r - exact(e)).powi(2);
                den += e.area * exact(e).powi(2);
            }
            Errors { element: Some((num / den).sqrt()), surface: Some(worst), ..Errors::default() }
        }
        CaseScene::Box => {
            let total: f64 = mesh.elements.iter().map(|e| e.area).sum();
            let e_bar = mesh.elements.iter().map(|e| e.emission.0.r * e.area).sum::<f64>() / total;
            let mean = mesh.elements.iter().zip(&b).map(|(e, v)| e.area * v.r).sum::<f64>() / total;
            Errors { surface: Some((mean / (e_bar / (1.0 - BOX_RHO)) - 1.0).abs()), ..Errors::default() }
        }
        CaseScene::Cornell => Errors::default(),
    }
}

/// A state some run passed through: what it had cost so far (meshing + solving, seconds) and how
/// far it was from the answer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reached {
    pub seconds: f64,
    pub error: f64,
    pub elements: usize,
    pub hemicube: usize,
    pub unshot: f64,
}

/// The frontier of error against time: for each target error, the quickest state at or below it
/// (`None` where no state got there). Every state counts, not only the runs' last ones, since a run
/// cut short at that moment would have shown it.
pub fn time_to_errors(states: &[Reached], targets: &[f64]) -> Vec<Option<Reached>> {
    targets
        .iter()
        .map(|&target| {
            states.iter().filter(|s| s.error <= target).min_by(|a, b| a.seconds.total_cmp(&b.seconds)).copied()
        })
        .collect()
}

/// Least-squares slope of log y against log x: the exponent `k` in `y ∝ x^k`.
pub fn fitted_exponent(points: &[(f64, f64)]) -> Option<f64> {
    let pts: Vec<(f64, f64)> =
        points.iter().filter(|(x, y)| *x > 0.0 && *y > 0.0).map(|(x, y)| (x.ln(), y.ln())).collect();
    if pts.len() < 2 {
        return None;
    }
    let n = pts.len() as f64;
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    (sxx > 0.0).then(|| sxy / sxx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_frontier_takes_the_quickest_state_at_or_below_each_error() {
        let at = |seconds, error| Reached { seconds, error, elements: 1, hemicube: 2, unshot: 0.1 };
        // A slow run that ends best, a fast one that stops early, and a slow state that is beaten.
        let states = [at(5.0, 0.009), at(3.0, 0.02), at(0.5, 0.05), at(1.0, 0.019), at(2.0, 0.015)];
        let got: Vec<Option<f64>> =
            time_to_errors(&states, &[0.05, 0.02, 0.015, 0.01, 0.005]).iter().map(|r| r.map(|r| r.seconds)).collect();
        assert_eq!(got, [Some(0.5), Some(1.0), Some(2.0), Some(5.0), None]);
    }

    #[test]
    fn exponent_of_a_power_law() {
        let pts: Vec<(f64, f64)> = [1.0, 2.0, 4.0, 8.0].iter().map(|&x: &f64| (x, 3.0 * x.powf(1.05))).collect();
        assert!((fitted_exponent(&pts).unwrap() - 1.05).abs() < 1e-12);
        assert_eq!(fitted_exponent(&[(1.0, 1.0)]), None);
    }

    #[test]
    fn analytic_cases_have_small_errors_at_modest_settings() {
        for scene in [CaseScene::Parallel, CaseScene::Perpendicular, CaseScene::Box] {
            let case = Case {
                scene,
                elements: 800,
                patch_elements: 1,
                hemicube: 64,
                threshold: 1e-4,
                max_shots: None,
                randomize: true,
                form_factors: FormFactors::Hybrid,
                overshoot: None,
            };
            let r = run(&case, &scene.build());
            let last = r.checkpoints.last().unwrap();
            let e = analytic_errors(scene, &r.model.mesh, &last.radiosity);
            println!("{scene:?}: {e:?}");
            // Measured: surface mean 0.030 % (parallel), 0.005 % (perpendicular), rounding (box);
            // element RMS 1.5 % and 2.3 %.
            let (surface, element) = match scene {
                CaseScene::Parallel => (0.0008, 0.04),
                CaseScene::Perpendicular => (0.00015, 0.06),
                _ => (1e-12, 0.0),
            };
            assert!(e.surface.unwrap() < surface, "{scene:?}: {e:?}");
            if let Some(el) = e.element {
                assert!(el < element, "{scene:?}: {e:?}");
            }
        }
    }
}
