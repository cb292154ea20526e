//! Hard inputs: each gives a clear error or a warning, never a panic, NaN or energy from nowhere.

use crate::common::*;
use hemirad::cancel::CancelToken;
use hemirad::pipeline::{self, PipelineError};
use hemirad::scene::{load_slice, ImportLimits, NoExternal, Scene};
use hemirad::settings::{Caps, Settings};
use hemirad::solver::{Quiet, Solver, StopReason};

fn settings() -> Settings {
    Settings {
        elements: Some(400),
        hemicube: Some(32),
        width: Some(48),
        height: Some(48),
        supersample: 2,
        ..Settings::default()
    }
}

fn from_json(json: &str) -> Scene {
    load_slice(json.as_bytes(), &NoExternal, "t.gltf", &ImportLimits::default()).unwrap()
}

/// Solves and renders; asserts everything is finite and power balances.
fn run(scene: Scene) -> (pipeline::Prepared, StopReason, Vec<[f32; 4]>) {
    let prepared =
        pipeline::prepare(scene, &settings(), &Caps::default(), 0.0, &hemirad::cancel::CancelToken::new()).unwrap();
    let mut solver = Solver::new(&prepared.model, settings().solver());
    let stop = solver.run(&CancelToken::new(), &mut Quiet);
    let b = solver.display_radiosity();
    assert!(b.iter().all(|v| v.is_finite() && v.min_channel() >= 0.0), "non-finite radiosity");
    let e = solver.energy();
    let balance = e.absorbed + e.escaped + e.unshot;
    assert!((balance - e.emitted).sum().abs() <= 1e-9 * e.emitted.sum().max(1e-300), "{e:?}");
    let img = prepared.render(&prepared.model, &b, None);
    assert!(img.pixels.iter().all(|p| p.iter().all(|c| c.is_finite())));
    let pixels = img.pixels.clone();
    drop(solver);
    (prepared, stop, pixels)
}

fn light_and_floor() -> Vec<Obj> {
    let mut light = quad_obj("light", 1.0);
    light.positions.reverse(); // face down
    light.emission = [1.0, 1.0, 1.0];
    light.strength = Some(5.0);
    vec![quad_obj("floor", 0.0), light]
}

#[test]
fn degenerate_sliver_and_non_finite_triangles() {
    let mut objs = light_and_floor();
    objs.push(Obj::new(
        "junk",
        vec![
            [0.0, 0.0, 0.5],
            [1.0, 0.0, 0.5],
            [2.0, 0.0, 0.5],           // collinear with the first two
            [0.5, 1e-7, 0.5],          // sliver
            [f32::MAX, f32::MAX, 0.5], // huge
            [0.3, 0.3, 0.5],
        ],
        vec![0, 1, 2, 0, 1, 3, 1, 1, 3, 0, 1, 4, 0, 4, 5, 0, 1, 5],
    ));
    let json = gltf_json(&objs, Some([0.5, 0.5, 3.0]));
    // NaN cannot be written in JSON; inject one into the scene after import.
    let mut scene = from_json(&json);
    let s =
        scene.surfaces.iter_mut().find(|s| s.source.mesh.as_ref().unwrap().name.as_deref() == Some("junk")).unwrap();
    s.positions[5].x = f32::NAN;
    let (p, _, _) = run(scene);
    assert!(p.warnings.iter().any(|w| w.contains("zero-area") && w.contains("non-finite")), "{:?}", p.warnings);
    // Collinear and repeated-index triangles are zero-area; NaN and f32::MAX corners are not usable.
    assert_eq!(p.model.mesh.stats.degenerate_dropped, 2, "{:?}", p.model.mesh.stats);
    assert_eq!(p.model.mesh.stats.non_finite_dropped, 3, "{:?}", p.model.mesh.stats);
    // The sliver (height 1e-7 over length 1) is a real triangle and stays.
    assert!(p.model.mesh.surfaces[2].area > 0.0);
}

#[test]
fn reflectance_of_one_is_clamped_with_a_warning() {
    let mut objs = light_and_floor();
    objs[0].base_color = [1.0, 1.0, 1.0];
    let scene = from_json(&gltf_json(&objs, Some([0.5, 0.5, 3.0])));
    assert!(scene.warnings.iter().any(|w| w.contains("clamped")), "{:?}", scene.warnings);
    assert!(scene.materials.iter().all(|m| m.reflectance.max_channel() < 1.0));
    run(scene);
}

#[test]
fn a_scene_without_light_gets_the_default_sky_with_a_warning() {
    let scene = from_json(&gltf_json(&[quad_obj("floor", 0.0)], Some([0.5, 0.5, 3.0])));
    let (p, stop, pixels) = run(scene);
    assert_eq!(stop, StopReason::Converged);
    assert!(p.warnings.iter().any(|w| w.contains("--sky") && w.contains("none")), "{:?}", p.warnings);
    assert!(pixels.iter().any(|px| px[0] > 0.0), "the default sky lights the floor");
    assert!(pixels.iter().any(|px| px[3] > 0.0), "the floor is drawn (coverage)");
}

#[test]
fn an_empty_scene_is_an_error() {
    let doc = r#"{"asset":{"version":"2.0"},"scene":0,"scenes":[{"nodes":[]}]}"#;
    let e = pipeline::prepare(from_json(doc), &settings(), &Caps::default(), 0.0, &hemirad::cancel::CancelToken::new())
        .err()
        .unwrap();
    assert!(matches!(e, PipelineError::Empty(_)), "{e}");
    assert!(e.to_string().contains("no triangles"), "{e}");
    // Only degenerate triangles: also empty, with a different reason.
    let flat = Obj::new("flat", vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], vec![0, 1, 2]);
    let e = pipeline::prepare(
        from_json(&gltf_json(&[flat], None)),
        &settings(),
        &Caps::default(),
        0.0,
        &hemirad::cancel::CancelToken::new(),
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("degenerate"), "{e}");
}

#[test]
fn huge_area_ratios_and_nearly_touching_surfaces_stay_finite() {
    // A 1 km ground with a 1 cm emitter 0.1 mm above it, and a 1 mm tile floating 1 µm above the
    // ground: tiny receivers, big shooters, near contacts.
    let ground = Obj::new(
        "ground",
        vec![[-500.0, -500.0, 0.0], [500.0, -500.0, 0.0], [500.0, 500.0, 0.0], [-500.0, 500.0, 0.0]],
        vec![0, 1, 2, 0, 2, 3],
    );
    let mut lamp = Obj::new(
        "lamp",
        vec![[0.0, 0.0, 1e-4], [0.01, 0.0, 1e-4], [0.01, 0.01, 1e-4], [0.0, 0.01, 1e-4]],
        vec![0, 2, 1, 0, 3, 2],
    );
    lamp.emission = [1.0, 0.5, 0.25];
    lamp.strength = Some(1000.0);
    let tile = Obj::new("tile", vec![[0.02, 0.0, 1e-6], [0.021, 0.0, 1e-6], [0.021, 0.001, 1e-6]], vec![0, 1, 2]);
    let scene = from_json(&gltf_json(&[ground, lamp, tile], Some([0.0, 0.0, 2.0])));
    let (_, stop, _) = run(scene);
    assert!(matches!(stop, StopReason::Converged));
}
