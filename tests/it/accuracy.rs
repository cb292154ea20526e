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

/// Per surface: (elements, shooting patches), both sides counted.
fn patches_per_surface(mesh: &hemirad::mesh::Mesh) -> Vec<(usize, usize)> {
    let mut out = vec![(0, std::collections::BTreeSet::new()); mesh.surfaces.len()];
    for e in &mesh.elements {
        let s = &mut out[e.surface as usize];
        s.0 += 1;
        s.1.insert(e.patch);
    }
    out.into_iter().map(|(n, p)| (n, p.len())).collect()
}

/// Shooting patches hold about `patch_elements` elements on every surface, emitters included
/// (emitting elements used to shoot one by one: 8 192 of the plates' 8 704 patches).
#[test]
fn patches_hold_their_size_on_every_surface() {
    let cornell =
        hemirad::scene::load_slice(hemirad::DEFAULT_SCENE, &hemirad::scene::NoExternal, "cornell", &Default::default())
            .expect("the built-in scene loads");
    let settings = Settings::default();
    for (name, scene) in [("plates", plates(false)), ("cornell", cornell)] {
        let cancel = CancelToken::new();
        let prepared = pipeline::prepare(scene, &settings, &Caps::default(), 0.0, &cancel).expect("prepares");
        let mesh = &prepared.model.mesh;
        let per = settings.patch_elements as f64;
        println!("{name}: {} elements, {} patches", mesh.elements.len(), mesh.patches.len());
        for (s, (n, p)) in patches_per_surface(mesh).into_iter().enumerate() {
            let want = n as f64 / per;
            println!("  surface {s}: {n} elements in {p} patches ({:.2}× elements / patch-elements)", p as f64 / want);
            // A light carrying more than `STRONG_EMITTER` of the power per group shoots element by
            // element (the Cornell box's); the plates' emitter does not.
            let strong = name == "cornell"
                && mesh.elements.iter().any(|e| e.surface as usize == s && e.emission.max_channel() > 0.0);
            if strong {
                assert_eq!(p, n, "{name} surface {s}: the strong light's elements shoot alone");
                continue;
            }
            // Measured 1.00× everywhere but the Cornell floor (1.12×: cut around the blocks).
            assert!(
                p as f64 <= 1.5 * want && p as f64 >= want / 1.5,
                "{name} surface {s}: {p} patches of {n} elements"
            );
        }
    }
}
