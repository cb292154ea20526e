//! Accuracy at the default settings, against closed forms and twin scenes.

use crate::common::*;
use glam::DVec3;
use hemirad::analytic::{parallel_rectangles, perpendicular_rectangles};
use hemirad::cancel::CancelToken;
use hemirad::pipeline::{self, Solved};
use hemirad::scene::Scene;
use hemirad::settings::{Caps, Settings};

/// Two unit plates: an emitter (E = 1 W/m², ρ = 0) and a grey receiver (ρ = 0.5) facing it 1 m
/// away, or standing on its edge. Surface 0 is the emitter, 1 the receiver.
fn plates(perpendicular: bool) -> Scene {
    let mut s = Scene::new();
    let light = s.add_material(material(0.0, 1.0 / std::f64::consts::PI));
    let grey = s.add_material(material(0.5, 0.0));
    add_quad(&mut s, "emitter", light, DVec3::ZERO, DVec3::X, DVec3::Y);
    if perpendicular {
        // Standing on the emitter's edge y = 1, facing −y.
        add_quad(&mut s, "receiver", grey, DVec3::new(0.0, 1.0, 0.0), DVec3::X, DVec3::Z);
    } else {
        add_quad(&mut s, "receiver", grey, DVec3::new(0.0, 0.0, 1.0), DVec3::Y, DVec3::X);
    }
    s
}

/// Meshes and solves `scene` as `hemirad render` does with `settings`.
fn run(scene: Scene, settings: &Settings) -> Solved {
    let cancel = CancelToken::new();
    let prepared = pipeline::prepare(scene, settings, &Caps::default(), 0.0, &cancel).expect("the scene prepares");
    pipeline::solve(&prepared, &cancel, &mut hemirad::solver::Quiet)
}

/// The receiver's mean radiosity (as solved, and as displayed) relative to `B = ρ F E`, one
/// bounce: the emitter reflects nothing, so nothing comes back.
fn plate_errors(perpendicular: bool, settings: &Settings) -> (f64, f64, Solved) {
    let solved = run(plates(perpendicular), settings);
    let f = if perpendicular { perpendicular_rectangles(1.0, 1.0, 1.0) } else { parallel_rectangles(1.0, 1.0, 1.0) };
    let exact = 0.5 * f;
    let mesh = &solved.model.mesh;
    let raw = surface_mean(mesh, &solved.solution.radiosity, 1).r / exact - 1.0;
    let shown = surface_mean(mesh, &solved.display, 1).r / exact - 1.0;
    (raw, shown, solved)
}

/// What is shown at the defaults keeps no over-shot power: overshooting used to leave its negative
/// remainder in the answer (+0.23 % shown, +0.63 % solved on the parallel plates; +0.15 % and
/// +0.57 % on the perpendicular ones).
#[test]
fn plates_at_the_defaults_match_the_closed_form() {
    // Measured −0.075 % and −0.070 % shown (−0.095 % and −0.140 % solved: the unshot remainder is
    // the ambient term's to show); the bound is the target.
    for (perpendicular, bound) in [(false, 0.001), (true, 0.001)] {
        let (raw, shown, solved) = plate_errors(perpendicular, &Settings::default());
        let s = &solved.solution;
        let net = s.energy.unshot.sum() / s.energy.emitted.sum();
        println!(
            "{}: {} elements, {} patches, {} shots, unshot {:.3} % (net {:+.3} %): receiver mean {:+.4} % solved, {:+.4} % shown",
            if perpendicular { "perpendicular" } else { "parallel" },
            solved.model.mesh.elements.len(),
            solved.model.mesh.patches.len(),
            s.progress.shots,
            s.progress.unshot_fraction * 100.0,
            net * 100.0,
            raw * 100.0,
            shown * 100.0
        );
        assert!(shown.abs() < bound, "shown {shown}");
        assert!(raw.abs() < 0.002, "solved {raw}");
        assert!(s.energy.unshot.sum() >= 0.0, "over-shot power left: {:?}", s.energy.unshot);
    }
}
