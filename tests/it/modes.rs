//! Every form-factor mode (`--form-factors hemicube | hybrid | raycast`) solved for real: against a
//! closed form, with the energy ledger checked after every shot and no element's radiosity below
//! zero.

use crate::common::*;
use crate::invariants::Ledger;
use glam::DVec3;
use hemirad::analytic::perpendicular_rectangles;
use hemirad::cancel::CancelToken;
use hemirad::formfactor::{FormFactors, NEAR_FIELD};
use hemirad::mesh::MeshSettings;
use hemirad::mesh::PatchId;
use hemirad::model::Model;
use hemirad::scene::Scene;
use hemirad::solver::{Solver, SolverSettings, StopReason};

const MODES: [FormFactors; 3] = [FormFactors::Hemicube, FormFactors::Hybrid, FormFactors::Raycast];

/// Solves `scene` in `mode` with the ledger checked after every shot; returns the solver's
/// radiosity, its lowest channel value, and the stop reason.
fn solve_checked(model: &Model, settings: SolverSettings) -> (Vec<hemirad::color::Radiosity>, f64, StopReason) {
    let mut solver = Solver::new(model, settings);
    let mut ledger = Ledger::new(&solver);
    let stop = solver.run(&CancelToken::new(), &mut ledger);
    let b = solver.radiosity().to_vec();
    let lowest = b.iter().map(|v| v.min_channel()).fold(f64::INFINITY, f64::min);
    (b, lowest, stop)
}

/// An emitter (radiance 1, ρ = 0) and, standing on its edge, a receiver (ρ = 0.5), both unit
/// squares: the receiver's mean radiosity is `ρ π F₁₂` exactly (equal areas, so `F₂₁ = F₁₂`), and
/// no light comes back.
fn perpendicular_plates() -> Scene {
    let mut s = Scene::new();
    let light = s.add_material(material(0.0, 1.0));
    let grey = s.add_material(material(0.5, 0.0));
    add_quad(&mut s, "light", light, DVec3::ZERO, DVec3::X, DVec3::Y);
    add_quad(&mut s, "receiver", grey, DVec3::new(0.0, 1.0, 0.0), DVec3::X, DVec3::Z);
    s
}

/// The perpendicular plates with the receiver turned to face away from the light and made
/// double-sided: its back elements receive what its front did, in every mode (the hemicube draws
/// a double-sided face seen from behind as its back element, a single-sided one as an occluder).
#[test]
fn a_double_sided_receiver_is_lit_on_its_back_in_every_mode() {
    let mut s = Scene::new();
    let light = s.add_material(material(0.0, 1.0));
    let grey = s.add_material(hemirad::scene::Material { double_sided: true, ..material(0.5, 0.0) });
    add_quad(&mut s, "light", light, DVec3::ZERO, DVec3::X, DVec3::Y);
    add_quad(&mut s, "receiver", grey, DVec3::new(0.0, 1.0, 0.0), DVec3::Z, DVec3::X);
    let model = Model::of(&s, &MeshSettings::new(1024));
    let exact = 0.5 * std::f64::consts::PI * perpendicular_rectangles(1.0, 1.0, 1.0);
    let mesh = &model.mesh;
    for mode in MODES {
        let settings = SolverSettings { threshold: 1e-6, form_factors: mode, ..SolverSettings::default() };
        let (b, _, stop) = solve_checked(&model, settings);
        assert_eq!(stop, StopReason::Converged, "{mode:?}");
        let (mut sum, mut area) = (0.0, 0.0);
        for (e, v) in mesh.elements.iter().zip(&b) {
            if e.surface == 1 && e.side == hemirad::mesh::Side::Back {
                sum += v.0.r * e.area;
                area += e.area;
            }
        }
        let got = sum / area;
        println!("double-sided receiver, back side, {mode:?}: B = {got:.7}, exact {exact:.7}");
        // Measured: hemicube −0.007 %, hybrid −0.008 %, raycast −0.021 %.
        let bound = if mode == FormFactors::Raycast { 0.0005 } else { 0.0002 };
        assert!((got / exact - 1.0).abs() < bound, "{mode:?}: {got} vs {exact}");
    }
}

#[test]
fn perpendicular_plates_in_every_mode() {
    let model = Model::of(&perpendicular_plates(), &MeshSettings::new(1024));
    let exact = 0.5 * std::f64::consts::PI * perpendicular_rectangles(1.0, 1.0, 1.0);
    for mode in MODES {
        let settings = SolverSettings { threshold: 1e-6, form_factors: mode, ..SolverSettings::default() };
        let (b, lowest, stop) = solve_checked(&model, settings);
        assert_eq!(stop, StopReason::Converged, "{mode:?}");
        let got = surface_mean(&model.mesh, &b, 1).r;
        let rel = got / exact - 1.0;
        println!("perpendicular plates, {mode:?}: B = {got:.7}, exact {exact:.7} ({:+.4} %)", rel * 100.0);
        assert!(lowest >= 0.0, "{mode:?}: an element ends with radiosity {lowest}");
        // Measured: hemicube +0.001 %, hybrid +0.004 %, raycast −0.074 %.
        let bound = match mode {
            FormFactors::Hemicube => 0.00003,
            FormFactors::Hybrid => 0.0001,
            FormFactors::Raycast => 0.002,
        };
        assert!(rel.abs() < bound, "{mode:?}: {got} vs {exact}");
    }
}

/// The Cornell box, interreflecting, with overshooting: in every mode the ledger holds shot by
/// shot and no element's solved radiosity goes below zero. Over-shot power is taken back through
/// the row it went out by (`Solver::shoot`); taken back through a freshly rotated hemicube it left
/// a few small elements below zero (down to −5e-3 W/m² at 2 000 elements, −1.5 at 20 000), hidden
/// by the display's clamp. The hemicube alone aliases most, so it runs under several seeds.
#[test]
fn the_cornell_box_in_every_mode_keeps_its_ledger_and_no_negative_light() {
    let scene = hemirad::scene::load_slice(
        hemirad::DEFAULT_SCENE,
        &hemirad::scene::NoExternal,
        "cornell.gltf",
        &hemirad::scene::ImportLimits::default(),
    )
    .unwrap();
    let model = Model::of(&scene, &MeshSettings::new(2000));
    let runs = MODES.iter().map(|&mode| (mode, 0)).chain((1..4).map(|seed| (FormFactors::Hemicube, seed)));
    for (mode, seed) in runs {
        let settings = SolverSettings { form_factors: mode, seed, ..SolverSettings::default() };
        let (b, lowest, stop) = solve_checked(&model, settings);
        let negative = b.iter().filter(|v| v.min_channel() < 0.0).count();
        println!(
            "Cornell box, {mode:?}, seed {seed}: {stop:?}, {negative} of {} elements below zero (lowest {lowest:e})",
            b.len()
        );
        assert_eq!(stop, StopReason::Converged, "{mode:?}");
        assert_eq!(negative, 0, "{mode:?}, seed {seed}: lowest radiosity {lowest}");
    }
}

/// Two unit squares a quarter metre apart, split down the middle by a black baffle standing from
/// one to the other. Each half of the emitter (radiance 1, ρ = 0) then sees only the facing half
/// of the receiver (ρ = 0.5): the receiver's mean radiosity is `ρ π F` with `F` the factor
/// between directly opposed ½ × 1 rectangles (Howell C-11). Without the baffle's shadow it would
/// be `ρ π F(1 × 1)`, 24 % more. The mean hides the near field: at this height the receivers
/// across the baffle lie beyond two patch sizes of every shooter, so the hemicube (or the far
/// ray) decides their shadow; [`a_baffle_shadows_receivers_inside_the_near_field`] is the test
/// of the near field's own shadow rays.
#[test]
fn a_baffle_inside_the_near_field_casts_its_shadow() {
    let h = 0.25;
    let mut s = Scene::new();
    let light = s.add_material(material(0.0, 1.0));
    let grey = s.add_material(material(0.5, 0.0));
    let black = s.add_material(material(0.0, 0.0));
    add_quad(&mut s, "light", light, DVec3::ZERO, DVec3::X, DVec3::Y);
    add_quad(&mut s, "receiver", grey, DVec3::new(0.0, 0.0, h), DVec3::Y, DVec3::X);
    add_quad(&mut s, "baffle", black, DVec3::new(0.5, 0.0, 0.0), DVec3::Y, DVec3::new(0.0, 0.0, h));
    let model = Model::of(&s, &MeshSettings::new(2048));
    let exact = 0.5 * std::f64::consts::PI * hemirad::analytic::parallel_rectangles(0.5, 1.0, h);
    let open = 0.5 * std::f64::consts::PI * hemirad::analytic::parallel_rectangles(1.0, 1.0, h);
    for mode in MODES {
        let settings = SolverSettings { threshold: 1e-6, form_factors: mode, ..SolverSettings::default() };
        let (b, lowest, stop) = solve_checked(&model, settings);
        assert_eq!(stop, StopReason::Converged, "{mode:?}");
        assert!(lowest >= 0.0, "{mode:?}: an element ends with radiosity {lowest}");
        let got = surface_mean(&model.mesh, &b, 1).r;
        let rel = got / exact - 1.0;
        println!(
            "baffle between plates {h} m apart, {mode:?}: B = {got:.6}, exact {exact:.6} ({:+.3} %; unshadowed {open:.6})",
            rel * 100.0
        );
        // Measured: hemicube +0.20 %, hybrid +0.17 %, raycast +0.20 %.
        assert!(rel.abs() < 0.005, "{mode:?}: {got} vs {exact}");
    }
}

/// Light on one side of a black baffle only, with the receiver 5 cm above: every
/// receiver element beyond the baffle is in full shadow (nothing but the baffle and the black
/// light plane faces it), so its radiosity must be zero. The gap is small next to the shooters'
/// patches, so the receivers just beyond the baffle lie inside the near field and get their
/// factor from the exact kernel: only its shadow rays put them in the dark. Planted, "the near
/// field's shadow rays are always clear" lights them to about the lit side's level.
#[test]
fn a_baffle_shadows_receivers_inside_the_near_field() {
    let h = 0.05;
    let mut s = Scene::new();
    let light = s.add_material(material(0.0, 1.0));
    let grey = s.add_material(material(0.5, 0.0));
    let black = s.add_material(material(0.0, 0.0));
    add_quad(&mut s, "light", light, DVec3::ZERO, DVec3::X * 0.5, DVec3::Y);
    add_quad(&mut s, "receiver", grey, DVec3::new(0.0, 0.0, h), DVec3::Y, DVec3::X);
    add_quad(&mut s, "baffle", black, DVec3::new(0.5, 0.0, 0.0), DVec3::Y, DVec3::new(0.0, 0.0, h));
    let model = Model::of(&s, &MeshSettings::new(1024));
    let mesh = &model.mesh;
    let beyond: Vec<usize> = (0..mesh.elements.len())
        .filter(|&j| mesh.elements[j].surface == 1 && mesh.elements[j].centroid.x > 0.5)
        .collect();
    // The test means something only if some of the dark receivers are in a shooter's near field.
    let near = beyond
        .iter()
        .filter(|&&j| {
            let e = &mesh.elements[j];
            let emitters = (0..mesh.patches.len() as u32)
                .map(PatchId)
                .filter(|&p| mesh.patch_members(p).first().is_some_and(|&m| mesh.elements[m as usize].surface == 0));
            emitters
                .map(|p| &mesh.patches[p.index()])
                .any(|p| (e.centroid - p.centroid).length() <= NEAR_FIELD * p.area.sqrt().max(e.area.sqrt()))
        })
        .count();
    assert!(near * 10 >= beyond.len(), "only {near} of {} shadowed receivers are in a near field", beyond.len());
    for mode in MODES {
        let settings = SolverSettings { threshold: 1e-6, form_factors: mode, ..SolverSettings::default() };
        let (b, lowest, stop) = solve_checked(&model, settings);
        assert_eq!(stop, StopReason::Converged, "{mode:?}");
        assert!(lowest >= 0.0, "{mode:?}: an element ends with radiosity {lowest}");
        let lit = surface_mean(mesh, &b, 1).r * 2.0;
        let brightest = beyond.iter().map(|&j| b[j].0.r).fold(0.0, f64::max);
        println!(
            "half-lit plates, {mode:?}: {near} of {} shadowed receivers in a near field, brightest {brightest:e} \
             (lit half mean {lit:.4})",
            beyond.len()
        );
        // The hemicube leaks a little where the baffle meets the receiver (a pixel's ray past the
        // contact line): about 1e-5 of the lit side. Through the baffle, the leak is of its order.
        assert!(brightest <= 1e-4 * lit, "{mode:?}: a receiver behind the baffle has radiosity {brightest}");
    }
}
