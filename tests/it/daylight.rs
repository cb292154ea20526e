//! The sun, the sky, the default sky and the ground, against closed forms.

use crate::common::*;
use crate::invariants::{check_scene, Outcome};
use glam::DVec3;
use hemirad::analytic::parallel_rectangles;
use hemirad::cancel::CancelToken;
use hemirad::color::{Irradiance, Radiance, Radiosity, Rgb};
use hemirad::mesh::MeshSettings;
use hemirad::model::Model;
use hemirad::pipeline;
use hemirad::scene::{load_slice, ImportLimits, Named, NoExternal, Scene, Sky, Sun};
use hemirad::settings::{Caps, Settings, SkyChoice, DEFAULT_SKY};
use hemirad::solver::{Quiet, Solver, SolverSettings, StopReason};
use std::f64::consts::PI;

fn sun(direction: DVec3, e: f64) -> Sun {
    Sun {
        node: Named { index: 0, name: None },
        direction: direction.normalize(),
        irradiance: Irradiance(Rgb::splat(e)),
    }
}

/// Solves `scene` meshed to `elements` with `sky` (the solver's own radiosity, no ambient term).
fn solve_lit(scene: &Scene, elements: usize, sky: Option<Sky>) -> (Model, Vec<Radiosity>, StopReason) {
    let mut model = Model::of(scene, &MeshSettings::new(elements));
    model.lights.sky = sky;
    let mut solver = Solver::new(&model, SolverSettings { threshold: 1e-6, ..SolverSettings::default() });
    let stop = solver.run(&CancelToken::new(), &mut Quiet);
    let b = solver.radiosity().to_vec();
    drop(solver);
    (model, b, stop)
}

/// A 2 m plate facing up, ρ = 0.5.
fn plate(normal_tilt: f64) -> Scene {
    let mut s = Scene::new();
    let m = s.add_material(material(0.5, 0.0));
    // Turned `normal_tilt` radians about the z axis: u along the tilted x, v along z, u × v up-ish.
    let u = DVec3::new(normal_tilt.cos(), normal_tilt.sin(), 0.0) * 2.0;
    add_quad(&mut s, "plate", m, DVec3::new(-1.0, 0.0, 1.0), u, DVec3::new(0.0, 0.0, -2.0));
    s
}

#[test]
fn a_plate_under_a_uniform_sky_shows_rho_pi_l() {
    let l = Rgb::new(2.0, 1.0, 0.5);
    let (model, b, stop) = solve_lit(&plate(0.0), 400, Some(Sky::Uniform(Radiance(l))));
    assert_eq!(stop, StopReason::Converged);
    for (e, v) in model.mesh.elements.iter().zip(&b) {
        assert!(e.normal.dot(DVec3::Y) > 0.999, "the plate faces up");
        let exact = l * (0.5 * PI);
        for (got, want) in v.to_array().into_iter().zip(exact.to_array()) {
            assert!((got / want - 1.0).abs() <= 1e-3, "B = {got}, ρπL = {want}");
        }
    }
    // Under the overcast sky a horizontal plate receives (7/9) π L₀.
    let (model, b, _) = solve_lit(&plate(0.0), 400, Some(Sky::Overcast(Radiance(Rgb::ONE))));
    let mean = surface_mean(&model.mesh, &b, 0).r;
    assert!((mean / (0.5 * 7.0 * PI / 9.0) - 1.0).abs() <= 1e-3, "{mean}");
}

#[test]
fn the_floor_of_an_open_box_sees_the_sky_through_its_opening() {
    // A 1 × 1 floor (ρ = 0.5) in black walls 0.5 high, open at the top: B = ρπL F(floor→opening).
    let (w, h) = (1.0, 0.5);
    let mut s = Scene::new();
    let floor = s.add_material(material(0.5, 0.0));
    let wall = s.add_material(material(0.0, 0.0));
    add_quad(&mut s, "floor", floor, DVec3::ZERO, DVec3::Z * w, DVec3::X * w);
    add_quad(&mut s, "x0", wall, DVec3::ZERO, DVec3::Y * h, DVec3::Z * w);
    add_quad(&mut s, "x1", wall, DVec3::X * w, DVec3::Z * w, DVec3::Y * h);
    add_quad(&mut s, "z0", wall, DVec3::ZERO, DVec3::X * w, DVec3::Y * h);
    add_quad(&mut s, "z1", wall, DVec3::Z * w, DVec3::Y * h, DVec3::X * w);
    let (model, b, stop) = solve_lit(&s, 4000, Some(Sky::Uniform(Radiance(Rgb::ONE))));
    assert_eq!(stop, StopReason::Converged);
    let mean = surface_mean(&model.mesh, &b, 0).r;
    let exact = 0.5 * PI * parallel_rectangles(w, w, h);
    let error = mean / exact - 1.0;
    println!("open box floor under a uniform sky: B = {mean:.5}, exact {exact:.5}, error {:.3} %", error * 100.0);
    assert!(error.abs() <= 5e-3, "{mean} against {exact}");
}

#[test]
fn a_plate_turned_30_degrees_from_the_sun_shows_rho_e_cos_30() {
    let e = 3.0;
    let tilt = 30f64.to_radians();
    let mut s = plate(tilt);
    // The sun straight overhead: the plate's normal is 30° off the way to it.
    s.lights.suns.push(sun(DVec3::NEG_Y, e));
    let (model, b, stop) = solve_lit(&s, 400, None);
    assert_eq!(stop, StopReason::Converged);
    let exact = 0.5 * e * tilt.cos();
    for (el, v) in model.mesh.elements.iter().zip(&b) {
        assert!((el.normal.dot(DVec3::Y) - tilt.cos()).abs() < 1e-6);
        assert!((v.r / exact - 1.0).abs() <= 1e-3, "B = {}, ρE cos 30° = {exact}", v.r);
    }
}

#[test]
fn a_blockers_sun_shadow_has_the_area_of_its_projection() {
    // A 1 m square facing up, 1 m above a 4 m ground, the sun slanting in: its shadow on the
    // ground is the square moved along the light, of area 1 m².
    let mut s = Scene::new();
    let ground = s.add_material(material(0.5, 0.0));
    let blocker = s.add_material(material(0.5, 0.0));
    add_quad(&mut s, "ground", ground, DVec3::new(-2.0, 0.0, -2.0), DVec3::Z * 4.0, DVec3::X * 4.0);
    add_quad(&mut s, "blocker", blocker, DVec3::new(-0.5, 1.0, -0.5), DVec3::Z, DVec3::X);
    let d = DVec3::new(0.3, -1.0, 0.2).normalize();
    s.lights.suns.push(sun(d, 1.0));
    let (model, b, _) = solve_lit(&s, 8000, None);
    let lit = 0.5 * -d.y;
    let (mut shadow, mut largest) = (0.0, 0.0f64);
    for (e, v) in model.mesh.elements.iter().zip(&b) {
        if e.surface == 0 {
            shadow += e.area * (1.0 - v.r / lit);
            largest = largest.max(e.area);
        }
    }
    println!("sun shadow of a 1 m² square: {shadow:.5} m² (largest ground element {largest:.5} m²)");
    assert!((shadow - 1.0).abs() <= largest, "shadow {shadow} m², element {largest} m²");
}

#[test]
fn scenes_with_sun_sky_and_ground_keep_the_ledger() {
    let mut s = Scene::new();
    let m = s.add_material(material(0.7, 0.0));
    inward_box(&mut s, DVec3::new(1.0, 1.0, 1.0), [m; 6]);
    s.lights.suns.push(sun(DVec3::new(0.5, -1.0, 0.3), 5.0));
    for sky in [SkyChoice::Auto, SkyChoice::Given(Sky::Overcast(Radiance(Rgb::splat(2.0))))] {
        let job = Settings {
            sky,
            ground: Some(0.4),
            max_shots: Some(40),
            elements: Some(600),
            ..crate::invariants::settings()
        };
        let outcome = check_scene(s.clone(), &job);
        assert!(matches!(outcome, Outcome::Solved(StopReason::Converged | StopReason::MaxShots)), "{outcome:?}");
    }
}

/// A one-quad glTF file, with a directional light when `light` is given.
fn gltf_scene(light: Option<serde_json::Value>, emission: f32) -> Scene {
    let mut floor = quad_obj("floor", 0.0);
    floor.emission = [emission; 3];
    let mut v: serde_json::Value = serde_json::from_str(&gltf_json(&[floor], None)).unwrap();
    if let Some(light) = light {
        v["extensionsUsed"].as_array_mut().unwrap().push(serde_json::json!("KHR_lights_punctual"));
        v["extensions"] = serde_json::json!({"KHR_lights_punctual": {"lights": [light]}});
        // The light's −z turned to point down −y.
        v["nodes"].as_array_mut().unwrap().push(serde_json::json!({
            "rotation": [-std::f64::consts::FRAC_1_SQRT_2, 0.0, 0.0, std::f64::consts::FRAC_1_SQRT_2],
            "extensions": {"KHR_lights_punctual": {"light": 0}}
        }));
        v["scenes"][0]["nodes"] = serde_json::json!([0, 1]);
    }
    load_slice(v.to_string().as_bytes(), &NoExternal, "sun.gltf", &ImportLimits::default()).unwrap()
}

fn prepare(scene: Scene, settings: &Settings) -> pipeline::Prepared {
    pipeline::prepare(scene, settings, &Caps::default(), 0.0, &CancelToken::new()).unwrap()
}

#[test]
fn directional_lights_import_as_suns_and_no_scene_with_light_gets_the_default_sky() {
    let lit =
        gltf_scene(Some(serde_json::json!({"type": "directional", "intensity": 2.0, "color": [1.0, 0.5, 1.0]})), 0.0);
    assert_eq!(lit.lights.suns.len(), 1);
    let s = &lit.lights.suns[0];
    assert!(s.direction.distance(DVec3::NEG_Y) < 1e-6, "{:?}", s.direction);
    assert_eq!(s.irradiance.0, Rgb::new(2.0, 1.0, 2.0));
    assert!(lit.warnings.iter().all(|w| !w.contains("directional")), "{:?}", lit.warnings);
    let p = prepare(lit, &Settings::default());
    assert_eq!(p.model.lights.sky, None);
    assert!(p.warnings.iter().all(|w| !w.contains("sky")), "{:?}", p.warnings);
    // An emissive surface is light of its own too.
    let p = prepare(gltf_scene(None, 1.0), &Settings::default());
    assert_eq!(p.model.lights.sky, None);
}

#[test]
fn a_scene_with_no_light_is_lit_by_the_default_sky_with_a_warning() {
    let p = prepare(gltf_scene(None, 0.0), &Settings::default());
    assert_eq!(p.model.lights.sky, Some(DEFAULT_SKY));
    let w = p.warnings.iter().find(|w| w.contains("sky")).expect("a warning about the sky");
    assert!(w.contains("--sky") && w.contains("none"), "says how to turn it off: {w}");
    // Turned off, it is black, and says so.
    let p = prepare(gltf_scene(None, 0.0), &Settings { sky: SkyChoice::None, ..Settings::default() });
    assert_eq!(p.model.lights.sky, None);
    assert!(p.warnings.iter().any(|w| w.contains("black")), "{:?}", p.warnings);
    // A sky that is asked for lights even a scene with a light.
    let given = Sky::Uniform(Radiance(Rgb::splat(3.0)));
    let p = prepare(gltf_scene(None, 1.0), &Settings { sky: SkyChoice::Given(given), ..Settings::default() });
    assert_eq!(p.model.lights.sky, Some(given));
}

#[test]
fn pixels_that_see_nothing_show_the_sky_and_alpha_stays_coverage() {
    let l = Rgb::new(2.0, 1.0, 0.25);
    let settings = Settings {
        sky: SkyChoice::Given(Sky::Uniform(Radiance(l))),
        elements: Some(200),
        ..crate::invariants::settings()
    };
    let p = prepare(gltf_scene(None, 0.0), &settings);
    let b = vec![Radiosity::default(); p.model.mesh.elements.len()];
    let image = p.render(&p.model, &b, Some((32, 32)));
    let (mut empty, mut covered) = (0, 0);
    for px in &image.pixels {
        let a = px[3];
        // The scene is black here: a pixel is the sky over the part of it that sees nothing.
        for (c, want) in px[..3].iter().zip(l.to_array()) {
            assert!((f64::from(*c) - want * f64::from(1.0 - a)).abs() < 1e-5, "pixel {px:?}");
        }
        empty += usize::from(a == 0.0);
        covered += usize::from(a == 1.0);
    }
    assert!(empty > 0 && covered > 0, "{empty} empty, {covered} covered pixels");
    // Without a sky the background stays black.
    let p = prepare(gltf_scene(None, 1.0), &crate::invariants::settings());
    let b = vec![Radiosity::default(); p.model.mesh.elements.len()];
    let image = p.render(&p.model, &b, Some((32, 32)));
    assert!(image.pixels.iter().filter(|px| px[3] == 0.0).all(|px| px[..3] == [0.0; 3]));
}

#[test]
fn a_ground_under_an_object_catches_its_shadow() {
    // A 1 m table top on a thin post, lit by the sun from straight above: the ground added under
    // it is in its shadow there, and lit around it. The sun's rays run exactly through the edges of
    // the top's elements (the ground and the top are bisected alike): they must not leak through.
    let mut s = Scene::new();
    let m = s.add_material(material(0.5, 0.0));
    add_quad(&mut s, "top", m, DVec3::new(0.0, 1.0, 0.0), DVec3::Z, DVec3::X);
    add_quad(&mut s, "post", m, DVec3::new(0.5, 0.0, 0.4), DVec3::Y, DVec3::Z * 0.2);
    s.lights.suns.push(sun(DVec3::NEG_Y, 1.0));
    let settings = Settings { ground: Some(0.5), sky: SkyChoice::None, elements: Some(2000), ..Settings::default() };
    let p = prepare(s, &settings);
    let solved = pipeline::solve(&p, &CancelToken::new(), &mut Quiet);
    let mesh = &solved.model.mesh;
    let ground = mesh.elements.iter().map(|e| e.surface).max().unwrap();
    let b = &solved.solution.radiosity;
    let (mut under, mut open) = (Vec::new(), Vec::new());
    for (e, v) in mesh.elements.iter().zip(b) {
        if e.surface == ground {
            let c = e.centroid;
            let inside = (0.1..0.9).contains(&c.x) && (0.1..0.9).contains(&c.z);
            let outside = !(-0.1..1.1).contains(&c.x) || !(-0.1..1.1).contains(&c.z);
            if inside {
                under.push(v.r);
            } else if outside {
                open.push(v.r);
            }
        }
    }
    assert!(!under.is_empty() && !open.is_empty());
    let max_under = under.iter().cloned().fold(0.0, f64::max);
    let min_open = open.iter().cloned().fold(f64::MAX, f64::min);
    assert!(max_under < 0.1 * min_open, "under the box {max_under}, in the open {min_open}");
}

/// A 1 m plate 1 m above a 4 m ground, under a sun from (0.3, −1, 0.2): its shadow on the ground
/// is the plate moved by `h · d_xz / |d_y|`, a parallelogram; `inside` says where a ground point is.
fn plate_over_ground(meshed: MeshSettings) -> (Model, Vec<Radiosity>, impl Fn(DVec3) -> f64) {
    let mut s = Scene::new();
    let m = s.add_material(material(0.5, 0.0));
    add_quad(&mut s, "ground", m, DVec3::new(-2.0, 0.0, 2.0), DVec3::X * 4.0, DVec3::Z * -4.0);
    add_quad(&mut s, "plate", m, DVec3::new(-0.5, 1.0, 0.5), DVec3::X, DVec3::NEG_Z);
    let d = DVec3::new(0.3, -1.0, 0.2).normalize();
    s.lights.suns.push(sun(d, 1.0));
    let mut model = Model::of(&s, &meshed);
    model.lights.sky = None;
    let mut solver = Solver::new(&model, SolverSettings { threshold: 1e-6, ..SolverSettings::default() });
    solver.run(&CancelToken::new(), &mut Quiet);
    let b = solver.radiosity().to_vec();
    drop(solver);
    let shift = DVec3::new(d.x, 0.0, d.z) / -d.y;
    // Signed distance inside the shadow square (positive inside), metres.
    let inside = move |x: DVec3| {
        let q = x - shift;
        (0.5 - q.x.abs()).min(0.5 - q.z.abs())
    };
    (model, b, inside)
}

#[test]
fn a_sun_shadow_edge_is_an_element_edge_and_stays_sharp_on_screen() {
    let (model, b, inside) = plate_over_ground(MeshSettings::new(3000));
    let mesh = &model.mesh;
    let corners = model.corner_values(&b);
    let lit = 0.5 * DVec3::new(0.3, -1.0, 0.2).normalize().y.abs(); // ρ E cos θ
    let (mut straddling, mut checked) = (0, 0);
    for (e, el) in mesh.elements.iter().enumerate() {
        if el.surface != 0 {
            continue;
        }
        let face = &mesh.faces[el.face as usize];
        let s = face.v.map(|v| inside(mesh.positions[v as usize]));
        let tol = 1e-6;
        if s.iter().any(|&x| x > tol) && s.iter().any(|&x| x < -tol) {
            straddling += 1;
            continue;
        }
        checked += 1;
        let shadowed = s.iter().any(|&x| x > tol);
        let want = if shadowed { 0.0 } else { lit };
        assert!((b[e].r - want).abs() <= 0.02 * lit, "element {e}: B {} for {want}", b[e].r);
        for k in 0..3 {
            let v = corners[mesh.corner_group[3 * e + k] as usize].r;
            assert!(
                (v - want).abs() <= 0.02 * lit,
                "element {e} corner {k}: {v} for {want} (shadow {shadowed}) s {s:?} at {:?} stats {:?}",
                mesh.positions[face.v[k] as usize],
                mesh.stats.contact
            );
        }
    }
    assert_eq!(straddling, 0, "{straddling} ground elements straddle the shadow's edge ({checked} do not)");

    // Meshing version 1 (no shadow lines) leaves the edge inside elements.
    let (model, _, inside) = plate_over_ground(MeshSettings { shadows: false, ..MeshSettings::new(3000) });
    let mesh = &model.mesh;
    let straddling = mesh
        .elements
        .iter()
        .filter(|el| el.surface == 0)
        .filter(|el| {
            let s = mesh.faces[el.face as usize].v.map(|v| inside(mesh.positions[v as usize]));
            s.iter().any(|&x| x > 1e-6) && s.iter().any(|&x| x < -1e-6)
        })
        .count();
    assert!(straddling > 0, "without shadow lines the edge runs through elements");
}
