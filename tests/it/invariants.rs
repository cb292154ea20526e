//! What must hold for any input: it is run by the importer fuzz target (`fuzz/`), by the fuzz
//! regression tests and by the triangle-soup property test.
//!
//! An input either fails with a non-empty reason, or it imports, meshes, solves (a tiny solve) and
//! renders (a tiny image) with finite, non-negative light, and with the solver's energy ledger
//! balanced after every shot: `emitted = absorbed + escaped + unshot`, and no shot reflects more
//! than it shoots. Any panic, even one the importer contains, is a failure.
//!
//! This file is also compiled into the fuzz crate (`#[path]`), so it uses nothing but `hemirad`.

#![allow(dead_code)]

use hemirad::cancel::CancelToken;
use hemirad::color::{Power, Rgb};
use hemirad::mesh::Mesh;
use hemirad::pipeline;
use hemirad::scene::{load_slice, ImportLimits, NoExternal, Scene, SceneError};
use hemirad::settings::{Caps, Settings};
use hemirad::solver::{Energy, Observer, Solver, SolverSettings, StopReason};

/// Import limits small enough that every input is cheap, whatever it declares.
pub fn limits() -> ImportLimits {
    ImportLimits {
        max_file_bytes: 1 << 20,
        max_triangles: 2_000,
        max_vertices: 6_000,
        max_nodes: 2_000,
        max_depth: 64,
        max_cameras: 64,
        max_texture_pixels: 1 << 16,
        max_total_texture_pixels: 1 << 17,
    }
}

/// A tiny job: a few hundred elements, an 8-pixel hemicube, a few shots, a 16 × 16 image.
pub fn settings() -> Settings {
    Settings {
        width: Some(16),
        height: Some(16),
        elements: Some(200),
        patch_elements: 4,
        hemicube: Some(8),
        max_shots: Some(6),
        supersample: 1,
        ..Settings::default()
    }
}

/// How far an input got.
#[derive(Debug, PartialEq, Eq)]
pub enum Outcome {
    /// The importer refused it.
    Refused,
    /// It imported, but there was nothing to solve (or no such camera).
    NotPrepared,
    /// It was solved and rendered.
    Solved(StopReason),
}

/// Runs one glTF (or GLB) input through import, meshing, a tiny solve and a tiny render.
pub fn check_gltf(bytes: &[u8]) -> Outcome {
    match load_slice(bytes, &NoExternal, "fuzz.gltf", &limits()) {
        Ok(scene) => check_scene(scene, &settings()),
        Err(e) => {
            assert!(!matches!(e, SceneError::ReaderPanic { .. }), "the reader panicked: {e}");
            assert!(!e.to_string().trim().is_empty(), "an error without a reason: {e:?}");
            Outcome::Refused
        }
    }
}

/// Meshes, solves and renders a scene, checking every invariant; panics on a violation.
pub fn check_scene(scene: Scene, job: &Settings) -> Outcome {
    let prepared = match pipeline::prepare(scene, job, &Caps::default(), 0.0, &hemirad::cancel::CancelToken::new()) {
        Ok(p) => p,
        Err(e) => {
            assert!(!e.to_string().trim().is_empty(), "an error without a reason: {e:?}");
            return Outcome::NotPrepared;
        }
    };
    check_mesh(&prepared.model.mesh);
    let mut solver = Solver::new(&prepared.model, job.solver());
    let mut ledger = Ledger::new(&solver);
    let stop = solver.run(&CancelToken::new(), &mut ledger);
    ledger.check(&solver);
    check_solution(&solver, job.solver());
    let shown = solver.display_radiosity();
    assert!(
        shown.iter().all(|b| b.is_finite() && b.min_channel() >= 0.0),
        "displayed radiosity not finite/non-negative"
    );
    let image = prepared.render(&prepared.model, &shown, None);
    assert_eq!(image.pixels.len(), image.width * image.height);
    for p in &image.pixels {
        assert!(p.iter().all(|c| c.is_finite() && *c >= 0.0), "pixel {p:?}");
        assert!(p[3] <= 1.0 + 1e-6, "coverage {}", p[3]);
    }
    let png = hemirad::output::encode_png(&image, &job.display()).expect("PNG encoding");
    assert!(png.starts_with(b"\x89PNG"));
    Outcome::Solved(stop)
}

fn check_mesh(mesh: &Mesh) {
    for e in &mesh.elements {
        assert!(e.area > 0.0 && e.area.is_finite(), "element area {}", e.area);
        assert!(e.centroid.is_finite() && e.normal.is_normalized(), "element {e:?}");
        assert!(e.reflectance.is_finite() && e.reflectance.min_channel() >= 0.0 && e.reflectance.max_channel() <= 1.0);
        assert!(e.emission.is_finite() && e.emission.min_channel() >= 0.0, "emission {:?}", e.emission);
    }
}

fn check_solution(solver: &Solver<'_>, settings: SolverSettings) {
    assert!(solver.radiosity().iter().all(|b| b.is_finite()), "radiosity is not finite");
    let p = solver.progress();
    if let Some(m) = settings.max_shots {
        assert!(p.shots <= m, "{} shots for a limit of {m}", p.shots);
    }
    assert!(p.unshot_fraction.is_finite(), "unshot fraction {}", p.unshot_fraction);
    assert!(solver.max_row_sum() <= 1.0 + 1e-9, "a hemicube row sums to {}", solver.max_row_sum());
}

/// Checks the energy ledger after every shot.
pub struct Ledger {
    last: Energy,
    /// The solver's shot count at the last check.
    checked: u64,
    pub shots: u64,
}

impl Ledger {
    pub fn new(solver: &Solver<'_>) -> Self {
        let e = solver.energy();
        assert!(e.emitted.is_finite() && e.emitted.min_channel() >= 0.0, "emitted {:?}", e.emitted);
        assert_eq!(e.unshot, e.emitted, "before any shot everything is unshot");
        Ledger { last: e, checked: 0, shots: 0 }
    }

    /// After every shot: the ledger balances, and what it booked is what the state and the shot's
    /// row say happened, each recomputed independently of the solver's own bookkeeping.
    pub fn check(&mut self, solver: &Solver<'_>) {
        let e = solver.energy();
        for (name, v) in [
            ("emitted", e.emitted),
            ("shot", e.shot),
            ("reflected", e.reflected),
            ("absorbed", e.absorbed),
            ("escaped", e.escaped),
            ("unshot", e.unshot),
        ] {
            assert!(v.is_finite(), "{name} is {v:?}");
        }
        // The scale of the sums: every term is at most this in size.
        let scale = abs(e.emitted) + abs(e.shot) + abs(e.reflected) + abs(e.absorbed) + abs(e.escaped);
        close("emitted = absorbed + escaped + unshot", e.emitted.0, (e.absorbed + e.escaped + e.unshot).0, scale);
        close("the unshot total is the patches' and lights' unshot power", e.unshot.0, solver.unshot_total().0, scale);
        self.check_state(solver, e);
        // The row is the last shot's: recompute it when exactly that shot is new since last time.
        let shots = solver.progress().shots;
        if shots == self.checked + 1 {
            self.check_shot(solver, e);
        }
        self.checked = shots;
        self.last = e;
    }

    /// What elements hold agrees with what the ledger says was reflected into them:
    /// `Σ_j A_j (B_j − E_j) = reflected` (every gain is added to a receiver's radiosity).
    fn check_state(&self, solver: &Solver<'_>, e: Energy) {
        let mesh = &solver.model().mesh;
        let (mut held, mut size) = (Rgb::ZERO, Rgb::ZERO);
        for (el, b) in mesh.elements.iter().zip(solver.radiosity()) {
            held += (b.0 - el.emission.0) * el.area;
            size += (b.0.map(f64::abs) + el.emission.0) * el.area;
        }
        close("Σ A (B − E) = reflected", held, e.reflected.0, size + abs(e.reflected) + abs(e.shot));
    }

    /// The last shot's row, recomputed: each receiver `j` that is not buried gets `ρ_j Φ F_j` as
    /// reflected power and absorbs `(1 − ρ_j) Φ F_j`; buried receivers and non-radiating backs
    /// absorb all they get; the rest escapes. The row's factors are non-negative and account for
    /// exactly the coverage the source reported, which sums to 1.
    fn check_shot(&self, solver: &Solver<'_>, e: Energy) {
        let Some(last) = solver.last_shot() else { return };
        let (shot, cov, row) = (last.power, last.coverage, last.row);
        let mesh = &solver.model().mesh;
        let buried = solver.model().accel.buried();
        let parts = [cov.elements, cov.occluders, cov.escaped];
        assert!(parts.iter().all(|c| c.is_finite() && *c >= -1e-12), "coverage {cov:?}");
        assert!(
            (parts.iter().sum::<f64>() - 1.0).abs() <= 1e-9,
            "coverage sums to {}: {cov:?}",
            parts.iter().sum::<f64>()
        );
        let mut landed = 0.0;
        let (mut reflected, mut absorbed) = (Rgb::ZERO, Rgb::ZERO);
        for &(j, f) in row {
            assert!(f.is_finite() && f >= 0.0, "F to element {} is {f}", j.0);
            landed += f;
            let incident = shot.0 * f;
            let rho = if buried[j.index()] { Rgb::ZERO } else { mesh.elements[j.index()].reflectance };
            reflected += rho * incident;
            absorbed += (Rgb::ONE - rho) * incident;
        }
        assert!(
            (landed - cov.elements).abs() <= 1e-9 * landed.max(1.0),
            "the row holds {landed}, its coverage says {}",
            cov.elements
        );
        absorbed += shot.0 * cov.occluders;
        // Increments are differences of running totals, exact only to the totals' rounding; the
        // recomputed sums differ from the solver's by their own rounding, a small part of |Φ|.
        let totals = abs(e.shot) + abs(e.reflected) + abs(e.absorbed) + abs(e.escaped);
        let scale = abs(shot) + totals * 1e-3;
        close("the shot's reflected power", (e.reflected - self.last.reflected).0, reflected, scale);
        close("the shot's absorbed power", (e.absorbed - self.last.absorbed).0, absorbed, scale);
        close("the shot's escaped power", (e.escaped - self.last.escaped).0, shot.0 * cov.escaped, scale);
        close("the power shot", (e.shot - self.last.shot).0, shot.0, scale);
    }
}

/// `got` equals `want` channel by channel to 1e-9 of `scale` (the size of the sums they come from).
fn close(what: &str, got: Rgb, want: Rgb, scale: Rgb) {
    for ((g, w), s) in channels(got).into_iter().zip(channels(want)).zip(channels(scale)) {
        assert!((g - w).abs() <= 1e-9 * s + 1e-300, "{what}: {g:e} against {w:e} (scale {s:e})");
    }
}

impl Observer for Ledger {
    fn on_shot(&mut self, solver: &Solver<'_>) {
        self.shots += 1;
        self.check(solver);
        assert!(solver.radiosity().iter().all(|b| b.is_finite()), "radiosity not finite after shot {}", self.shots);
    }
}

fn abs(v: Power) -> Rgb {
    v.0.map(f64::abs)
}

fn channels(v: Rgb) -> [f64; 3] {
    v.to_array()
}
