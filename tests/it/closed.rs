//! Closed scenes with known answers, and energy bookkeeping (docs/references.md §4.4, §4.5).

use crate::common::*;
use glam::DVec3;
use hemirad::cancel::CancelToken;
use hemirad::mesh::MeshSettings;
use hemirad::model::Model;
use hemirad::scene::Scene;
use hemirad::solver::{Quiet, Solver, SolverSettings, StopReason};

fn rel_rms(values: &[(f64, f64)]) -> f64 {
    let num: f64 = values.iter().map(|(a, b)| (a - b) * (a - b)).sum();
    let den: f64 = values.iter().map(|(_, b)| b * b).sum();
    (num / den).sqrt()
}

#[test]
fn closed_sphere_with_a_partial_emitter_matches_the_closed_form() {
    // Inside a sphere F_ij = A_j / A_total, so B_i = E_i + ρ Ē / (1 − ρ) (docs/references.md §4.4).
    let (p, tris) = inward_icosphere(3, 1.0);
    let rho = 0.5;
    let mut s = Scene::new();
    let light = s.add_material(material(rho, 1.0));
    let wall = s.add_material(material(rho, 0.0));
    let (cap, rest): (Vec<[u32; 3]>, Vec<[u32; 3]>) =
        tris.iter().partition(|t| t.iter().map(|&i| p[i as usize].y).sum::<f32>() / 3.0 > 0.8);
    s.add_surface("cap", light, p.clone(), cap).unwrap();
    s.add_surface("rest", wall, p, rest).unwrap();
    let n = tris.len();
    let (model, b, stop, energy, shots) = solve(&s, n, SolverSettings { threshold: 1e-4, ..SolverSettings::default() });
    let mesh = &model.mesh;
    assert_eq!(stop, StopReason::Converged);
    assert_eq!(mesh.elements.len(), n, "no refinement: facets are the elements");
    let total: f64 = mesh.elements.iter().map(|e| e.area).sum();
    let e_bar: f64 = mesh.elements.iter().map(|e| e.emission.r * e.area).sum::<f64>() / total;
    let mut pairs = Vec::new();
    for (e, v) in mesh.elements.iter().zip(&b) {
        let exact = e.emission.r + rho * e_bar / (1.0 - rho);
        assert!(v.is_finite() && v.r >= 0.0);
        pairs.push((v.r, exact));
    }
    let rms = rel_rms(&pairs);
    let walls: Vec<(f64, f64)> =
        mesh.elements.iter().zip(&pairs).filter(|(e, _)| e.surface == 1).map(|(_, p)| *p).collect();
    let wall_mean = walls.iter().map(|p| p.0).sum::<f64>() / walls.len() as f64;
    let wall_exact = walls[0].1;
    println!(
        "sphere, {n} facets, {shots} shots: element RMS error {:.3} %, wall mean {wall_mean:.5} vs {wall_exact:.5} ({:+.3} %), escaped {:.2e} of emitted",
        rms * 100.0,
        (wall_mean / wall_exact - 1.0) * 100.0,
        energy.escaped.sum() / energy.emitted.sum()
    );
    // Facets are flat (F_ii = 0) and sit inside the sphere, so the tessellation itself is off by a
    // little; element noise is the hemicube's aliasing.
    // Measured 0.135 % at 1 280 facets.
    assert!(rms < 0.0035, "RMS {rms}");
    assert!((wall_mean / wall_exact - 1.0).abs() < 0.01);
    assert!(energy.escaped.sum() < 1e-6 * energy.emitted.sum(), "a closed sphere leaks: {:?}", energy.escaped);
}

fn closed_box(rho: f64, light_emission: f64) -> Scene {
    let mut s = Scene::new();
    let wall = s.add_material(material(rho, 0.0));
    let light = s.add_material(material(rho, light_emission));
    inward_box(&mut s, DVec3::new(1.0, 0.8, 1.2), [wall, wall, wall, light, wall, wall]);
    s
}

#[test]
fn closed_box_with_high_reflectance_reaches_energy_balance() {
    let rho = 0.98;
    let s = closed_box(rho, 1.0);
    let model = Model::of(&s, &MeshSettings::new(200));
    let mesh = &model.mesh;
    let mut solver = Solver::new(
        &model,
        SolverSettings { hemicube: 32, threshold: 1e-3, max_shots: Some(100_000), ..SolverSettings::default() },
    );
    let stop = solver.run(&CancelToken::new(), &mut Quiet);
    let b = solver.radiosity();
    assert!(b.iter().all(|v| v.is_finite() && v.min_channel() >= 0.0), "NaN or negative radiosity");
    let area: f64 = mesh.elements.iter().map(|e| e.area).sum();
    let emitted: f64 = mesh.elements.iter().map(|e| e.emission.r * e.area).sum();
    let sum_ab: f64 = mesh.elements.iter().zip(b).map(|(e, v)| v.r * e.area).sum();
    let unshot = solver.unshot_total().r;
    // Reciprocity + closure: Σ A B = (Σ E A − ρ U) / (1 − ρ) after any number of shots.
    let identity = (emitted - rho * unshot) / (1.0 - rho);
    let energy = solver.energy();
    println!(
        "box ρ = {rho}: {:?} after {} shots, unshot {:.2e}; Σ A B = {sum_ab:.6} vs {identity:.6}; converged mean {:.5} vs Ē/(1−ρ) = {:.5}; escaped {:.2e}",
        stop,
        solver.progress().shots,
        solver.progress().unshot_fraction,
        sum_ab / area,
        emitted / area / (1.0 - rho),
        energy.escaped.r / energy.emitted.r
    );
    assert!((sum_ab / identity - 1.0).abs() < 1e-6, "{sum_ab} vs {identity}");
    // With the ambient term the displayed mean is the converged one already.
    let shown: f64 = mesh.elements.iter().zip(solver.display_radiosity()).map(|(e, v)| v.r * e.area).sum();
    assert!((shown / area / (emitted / area / (1.0 - rho)) - 1.0).abs() < 1e-5);
    assert!(matches!(stop, StopReason::Converged | StopReason::MaxShots));
    assert!(energy.escaped.r < 1e-6 * energy.emitted.r, "closed box leaks {:?}", energy.escaped);
    assert!(solver.max_row_sum() <= 1.0 + 1e-6);
}

#[test]
fn white_furnace_is_uniform() {
    // Uniform E and ρ in a closed room: B = E / (1 − ρ) everywhere, whatever the geometry.
    let rho = 0.7;
    let mut s = Scene::new();
    let m = s.add_material(material(rho, 1.0));
    inward_box(&mut s, DVec3::new(1.0, 2.0, 0.5), [m; 6]);
    let (model, b, stop, _, _) = solve(&s, 1500, SolverSettings { threshold: 1e-5, ..SolverSettings::default() });
    let mesh = &model.mesh;
    assert_eq!(stop, StopReason::Converged);
    let exact = std::f64::consts::PI / (1.0 - rho);
    let pairs: Vec<(f64, f64)> = b.iter().map(|v| (v.g, exact)).collect();
    let rms = rel_rms(&pairs);
    let area: f64 = mesh.elements.iter().map(|e| e.area).sum();
    let mean: f64 = mesh.elements.iter().zip(&b).map(|(e, v)| v.g * e.area).sum::<f64>() / area;
    println!("furnace: element RMS deviation {:.3} %, area mean {:+.2e} relative", rms * 100.0, mean / exact - 1.0);
    assert!((mean / exact - 1.0).abs() < 2e-5);
    // Elementwise deviation is what is left of aliasing and proximity error (the near field, largest
    // in the corners, is computed exactly by default); the area mean is exact by reciprocity.
    assert!(rms < 0.01, "{rms}");
}

#[test]
fn power_is_conserved_shot_by_shot_in_the_cornell_box() {
    let scene =
        hemirad::scene::load_slice(hemirad::DEFAULT_SCENE, &hemirad::scene::NoExternal, "cornell", &Default::default())
            .unwrap();
    let model = Model::of(&scene, &MeshSettings::new(2000));
    let mut solver = Solver::new(
        &model,
        SolverSettings { hemicube: 64, threshold: 1e-9, max_shots: Some(1500), ..SolverSettings::default() },
    );
    let stop = solver.run(&CancelToken::new(), &mut Quiet);
    assert_eq!(stop, StopReason::MaxShots);
    let e = solver.energy();
    let balance = e.absorbed + e.escaped + e.unshot;
    for (got, want) in [(balance.r, e.emitted.r), (balance.g, e.emitted.g), (balance.b, e.emitted.b)] {
        assert!((got / want - 1.0).abs() < 1e-9, "{got} vs {want}");
    }
    let exact_unshot = solver.unshot_total();
    assert!((exact_unshot - e.unshot).sum().abs() < 1e-9 * e.emitted.sum());
    // Reflected power never exceeds what was shot times the largest reflectance.
    assert!(e.reflected.max_channel() <= e.shot.max_channel() * 0.9);
    assert!(solver.radiosity().iter().all(|v| v.is_finite() && v.min_channel() >= 0.0));
}

#[test]
fn overshooting_needs_fewer_shots_in_a_bright_room() {
    // docs/references.md §2.3: with ρ = 0.95 plain shooting needs many passes over the room; handing out
    // more than the unshot power (and taking the excess back later) converges in far fewer shots.
    let rho = 0.95;
    let s = closed_box(rho, 1.0);
    let model = Model::of(&s, &MeshSettings { elements_per_patch: 1, ..MeshSettings::new(384) });
    let mesh = &model.mesh;
    let run = |overshoot| {
        let settings = SolverSettings { hemicube: 32, threshold: 1e-2, overshoot, ..SolverSettings::default() };
        let mut solver = Solver::new(&model, settings);
        let stop = solver.run(&CancelToken::new(), &mut Quiet);
        assert_eq!(stop, StopReason::Converged);
        let area: f64 = mesh.elements.iter().map(|e| e.area).sum();
        let shown: f64 =
            mesh.elements.iter().zip(solver.display_radiosity()).map(|(e, v)| v.r * e.area).sum::<f64>() / area;
        let e = solver.energy();
        assert!(((e.absorbed + e.escaped + e.unshot).r / e.emitted.r - 1.0).abs() < 1e-9);
        (solver.progress().shots, shown, solver.overshoot())
    };
    let (plain, mean_plain, _) = run(Some(1.0));
    let (over, mean_over, omega) = run(None);
    let exact = mesh.elements.iter().map(|e| e.emission.r * e.area).sum::<f64>()
        / mesh.elements.iter().map(|e| e.area).sum::<f64>()
        / (1.0 - rho);
    println!(
        "ρ = {rho}: {plain} shots plain, {over} with ω = {omega:.2} ({:.2}× fewer); displayed means {:+.3} % and {:+.3} % from Ē/(1−ρ)",
        plain as f64 / over as f64,
        (mean_plain / exact - 1.0) * 100.0,
        (mean_over / exact - 1.0) * 100.0
    );
    assert!(plain as f64 >= 2.0 * over as f64, "{plain} vs {over}");
    assert!((mean_over / exact - 1.0).abs() < 0.02);
}
