//! The default and the adaptive settings against a converged path-traced image of the same scene and camera
//! (`tests/pathtrace/`: Mitsuba 3, 131 072 samples per pixel, box-filtered pixels), and the element
//! radiosity against the independent reference solver.

use hemirad::cancel::CancelToken;
use hemirad::color::Rgb;
use hemirad::formfactor::FormFactors;
use hemirad::metrics::{relative_l2, unlit_pixels};
use hemirad::output::decode_exr;
use hemirad::pipeline;
use hemirad::reference::element_error;
use hemirad::scene::{load_slice, ImportLimits, NoExternal};
use hemirad::settings::{Caps, Settings};
use hemirad::solver::Quiet;

fn read(name: &str) -> hemirad::render::LinearImage {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/pathtrace/reference").join(name);
    decode_exr(&std::fs::read(&p).unwrap()).unwrap()
}

/// One row of the README's accuracy table.
struct Row {
    all: f64,
    off_light: f64,
    elements: usize,
    shots: u64,
    /// Planning, meshing (with adaptive rounds) and solve, seconds.
    seconds: f64,
    hemicube: usize,
    stop: &'static str,
}

/// Relative L2 error (all pixels, off the light) and element count of the Cornell box at 256²
/// with `settings`.
fn cornell_error(settings: Settings) -> (f64, f64, usize) {
    let r = cornell_row(settings);
    (r.all, r.off_light, r.elements)
}

fn cornell_row(settings: Settings) -> Row {
    let reference = read("cornell_256.exr");
    let unlit = unlit_pixels(&read("cornell_256_mask.exr"));
    let scene = load_slice(hemirad::DEFAULT_SCENE, &NoExternal, "cornell.gltf", &ImportLimits::default()).unwrap();
    let settings = Settings { width: Some(256), height: Some(256), ..settings };
    let started = std::time::Instant::now();
    let prepared = pipeline::prepare(scene, &settings, &Caps::default(), 0.0, &CancelToken::new()).unwrap();
    let solved = pipeline::solve(&prepared, &CancelToken::new(), &mut Quiet);
    let seconds = started.elapsed().as_secs_f64();
    let image = prepared.render(&solved.model, &solved.display, None);
    let all = relative_l2(&image, &reference, None).unwrap();
    let off_light = relative_l2(&image, &reference, Some(&unlit)).unwrap();
    println!(
        "Cornell 256², {} elements, {} shots: relative L2 {:.2} % over all pixels, {:.2} % off the light",
        solved.model.mesh.elements.len(),
        solved.solution.progress.shots,
        all * 100.0,
        off_light * 100.0
    );
    Row {
        all,
        off_light,
        elements: solved.model.mesh.elements.len(),
        shots: solved.solution.progress.shots,
        seconds,
        hemicube: prepared.settings.hemicube_resolution(),
        stop: solved.solution.stop.as_str(),
    }
}

/// The README's accuracy table, measured (in a release build; times are one run's).
#[test]
#[ignore = "a measurement: run with --release -- --ignored --nocapture"]
fn readme_accuracy_table() {
    let rows = [
        ("defaults", Settings::default()),
        ("`--meshing 5`", Settings { meshing: Some(5), ..Settings::default() }),
        ("`--form-factors hemicube`", Settings { form_factors: FormFactors::Hemicube, ..Settings::default() }),
        (
            "`--elements 3500 --hemicube 100`",
            Settings { elements: Some(3500), hemicube: Some(100), ..Settings::default() },
        ),
        ("`--adaptive --elements 5000`", Settings { elements: Some(5000), adaptive: true, ..Settings::default() }),
        (
            "`--adaptive --elements 5000 --meshing 5`",
            Settings { elements: Some(5000), adaptive: true, meshing: Some(5), ..Settings::default() },
        ),
    ];
    println!("| settings | elements | shots | solve | all pixels | pixels not seeing the light |");
    for (name, settings) in rows {
        let r = cornell_row(settings);
        println!(
            "| {name} | {} | {} | {:.2} s | {:.2} % | {:.2} % |",
            r.elements,
            r.shots,
            r.seconds,
            100.0 * r.all,
            100.0 * r.off_light
        );
    }
}

#[test]
fn default_settings_are_close_to_the_path_tracer() {
    let (all, off_light, _) = cornell_error(Settings::default());
    // Measured: `cargo test --release --test it readme_accuracy_table -- --ignored --nocapture`.
    // The accuracy target is 2 %; off the light the bound sits just above what seeds 0–2 measure
    // (README, accuracy), so a change that loses a tenth of a point fails here.
    assert!(all < 0.018, "all pixels: {all}");
    assert!(off_light < 0.0125, "pixels not seeing the light: {off_light}");
}

/// Relative L2 error over all pixels of `scenes/outdoor.gltf` (three blocks on a ground under a sun)
/// at 256² with `settings`, against the path-traced `reference` of the same lighting.
fn outdoor_error(settings: Settings, reference: &str) -> f64 {
    let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/outdoor.gltf");
    let scene =
        load_slice(&std::fs::read(file).unwrap(), &NoExternal, "outdoor.gltf", &ImportLimits::default()).unwrap();
    let settings = Settings { width: Some(256), height: Some(256), ..settings };
    let prepared = pipeline::prepare(scene, &settings, &Caps::default(), 0.0, &CancelToken::new()).unwrap();
    let solved = pipeline::solve(&prepared, &CancelToken::new(), &mut Quiet);
    let image = prepared.render(&solved.model, &solved.display, None);
    let all = relative_l2(&image, &read(reference), None).unwrap();
    println!(
        "outdoor 256², {} elements: relative L2 {:.2} % over all pixels",
        solved.model.mesh.elements.len(),
        100.0 * all
    );
    all
}

/// The sun's hard shadows are meshed to (`hemirad::mesh::shadow`): at the defaults the outdoor
/// scene lands within the 2 % of the path tracer, under the sun alone and with a sky.
#[test]
fn sun_and_sky_at_the_defaults_are_close_to_the_path_tracer() {
    // Measured (README, "Sun and sky"): 1.09 % and 1.53 %; without the shadow lines 3.88 and
    // 2.81 %. The sky's reference carries 1.37 % of noise of its own.
    let sun = outdoor_error(Settings::default(), "outdoor_256.exr");
    assert!(sun < 0.013, "sun: {sun}");
    let sky = outdoor_error(Settings { sky: "0.3".parse().unwrap(), ..Settings::default() }, "outdoor_sky_256.exr");
    assert!(sky < 0.018, "sun and sky: {sky}");
}

/// Meshing version 5 (penumbra lines, asked for by name) at the defaults otherwise: measured
/// 0.98 % off the light (seeds 1 and 2: 1.03 and 0.99 %), where version 3 measures 1.11 %.
#[test]
fn penumbra_meshing_is_within_one_per_cent_of_the_path_tracer() {
    let (_, off_light, _) = cornell_error(Settings { meshing: Some(5), ..Settings::default() });
    assert!(off_light < 0.0105, "pixels not seeing the light: {off_light}");
}

/// Adaptive meshing reaches the uniform default mesh's error off the light with at least three
/// times fewer elements (`hemirad render --adaptive --elements 5000`, which takes R = 256).
#[test]
fn adaptive_meshing_matches_the_uniform_error_with_a_third_of_the_elements() {
    let (_, uniform, n_uniform) = cornell_error(Settings::default());
    let (_, adaptive, n_adaptive) =
        cornell_error(Settings { elements: Some(5000), adaptive: true, hemicube: None, ..Settings::default() });
    assert!(3 * n_adaptive <= n_uniform, "{n_adaptive} adaptive against {n_uniform} uniform elements");
    assert!(adaptive < uniform * 1.02, "adaptive {adaptive} against uniform {uniform}");
}

/// The progressive solver at its defaults, through each row source, against the independent
/// reference solver (`hemirad::reference`: quadrature kernels, brute-force rays against the scene's
/// own triangles, Gauss–Seidel) on the same mesh of the Cornell box: element radiosity,
/// area-weighted relative RMS. Planted in the solver and seen to fail it: emission without the π
/// of `B = πL` (68 %), every bounce scaled by 0.9 (2.4 %). Not caught here: shadow rays of the
/// hybrid's near field that always come out clear (0.315 %; the box has few occluders within the
/// near field of a patch), which `modes::a_baffle_shadows_receivers_inside_the_near_field` catches.
#[test]
fn the_progressive_solver_matches_the_reference_solver() {
    let scene = load_slice(hemirad::DEFAULT_SCENE, &NoExternal, "cornell.gltf", &ImportLimits::default()).unwrap();
    // The default meshing, and version 5's penumbra lines (whose slivers once seemed to put the
    // hybrid at 2.4 %: the reference had scaled its ray lift to a far, unused mesh position).
    for meshing in [hemirad::settings::DEFAULT_MESHING, 5] {
        let mut reference = None;
        for mode in [FormFactors::Hybrid, FormFactors::Hemicube, FormFactors::Raycast] {
            let settings =
                Settings { elements: Some(2000), form_factors: mode, meshing: Some(meshing), ..Settings::default() };
            let prepared =
                pipeline::prepare(scene.clone(), &settings, &Caps::default(), 0.0, &CancelToken::new()).unwrap();
            let solved = pipeline::solve(&prepared, &CancelToken::new(), &mut Quiet);
            let mesh = &solved.model.mesh;
            let b: Vec<Rgb> = solved.display.iter().map(|v| v.0).collect();
            // Meshing does not depend on the row source: one reference serves every mode.
            let reference = reference.get_or_insert_with(|| hemirad::reference::solve(&scene, mesh));
            assert_eq!(reference.radiosity.len(), mesh.elements.len(), "meshing {meshing}, {mode:?}");
            let error = element_error(mesh, &b, &reference.radiosity);
            println!(
                "Cornell box, meshing {meshing}, {} elements, {mode:?}: element error {:.3} % against the reference \
             ({:.1} s, {} rays)",
                mesh.elements.len(),
                100.0 * error,
                reference.seconds,
                reference.rays
            );
            // Measured (version 3, version 5): hybrid 0.23 %, 0.26 %; hemicube 1.08 %, 0.88 %;
            // raycast 0.29 %, 0.31 % (`cargo test --test it progressive_solver_matches --
            // --nocapture`); the reference's own error here is about 0.1 %
            // (`reference::tests::the_reference_solver_converges`).
            let bound = match mode {
                FormFactors::Hybrid => 0.007,
                FormFactors::Hemicube => 0.022,
                FormFactors::Raycast => 0.009,
            };
            assert!(error < bound, "meshing {meshing}, {mode:?}: element error {error}");
        }
    }
}

/// Error against time over a grid of uniform meshes and hemicube resolutions (the data behind the
/// time-budget planner's choices).
#[test]
#[ignore = "a measurement: run with --release -- --ignored --nocapture"]
fn error_against_time_over_meshes_and_resolutions() {
    println!("| elements | hemicube | shots | meshing + solve | off the light |");
    for n in [1000, 1500, 2500, 4000, 6000, 9000, 14000, 20000, 30000] {
        for r in [32, 48, 64, 96, 128] {
            let row = cornell_row(Settings { elements: Some(n), hemicube: Some(r), ..Settings::default() });
            println!(
                "| {} | {r} | {} | {:.3} s | {:.2} % |",
                row.elements,
                row.shots,
                row.seconds,
                100.0 * row.off_light
            );
        }
    }
}

/// The error a time limit buys on the Cornell box, the mesh planned for it and the time it took
/// (planning, meshing and solving).
#[test]
#[ignore = "a measurement: run with --release -- --ignored --nocapture"]
fn time_budget_table() {
    println!("| time limit | elements | hemicube | shots | stop | taken | off the light |");
    for t in [0.3, 1.0, 3.0, 10.0] {
        // Planned for the time, and (as before there was a plan) the default mesh cut short.
        for elements in [None, Some(hemirad::settings::DEFAULT_ELEMENTS)] {
            let r = cornell_row(Settings { time_limit: Some(t), elements, ..Settings::default() });
            let how = if elements.is_some() { " (default mesh)" } else { "" };
            println!(
                "| {t} s{how} | {} | {} | {} | {} | {:.2} s | {:.2} % |",
                r.elements,
                r.hemicube,
                r.shots,
                r.stop,
                r.seconds,
                100.0 * r.off_light
            );
        }
    }
}
