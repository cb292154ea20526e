//! The default settings against a converged path-traced image of the same scene and camera
//! (`tests/pathtrace/`: Mitsuba 3, 16 384 samples per pixel, box-filtered pixels).

use hemirad::metrics::{relative_l2, unlit_pixels};
use hemirad::output::decode_exr;
use hemirad::pipeline::{self, Caps, JobSettings};
use hemirad::scene::{load_slice, ImportLimits, NoExternal};
use hemirad::solver::{CancelToken, Quiet, Solver};

fn read(name: &str) -> hemirad::render::LinearImage {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/pathtrace/reference").join(name);
    decode_exr(&std::fs::read(&p).unwrap()).unwrap()
}

#[test]
fn default_settings_are_close_to_the_path_tracer() {
    let reference = read("cornell_256.exr");
    let unlit = unlit_pixels(&read("cornell_256_mask.exr"));
    let scene = load_slice(hemirad::DEFAULT_SCENE, &NoExternal, "cornell.gltf", &ImportLimits::default()).unwrap();
    let settings = JobSettings { width: Some(256), height: Some(256), ..JobSettings::default() };
    let prepared = pipeline::prepare(scene, &settings, &Caps::default(), 0.0).unwrap();
    let mut solver = Solver::new(&prepared.mesh, settings.solver());
    solver.run(&CancelToken::new(), &mut Quiet);
    let image = prepared.render(&solver.display_radiosity(), None);
    let all = relative_l2(&image, &reference, None).unwrap();
    let off_light = relative_l2(&image, &reference, Some(&unlit)).unwrap();
    println!(
        "Cornell 256², defaults ({} elements, {} shots): relative L2 {:.2} % over all pixels, {:.2} % off the light",
        prepared.mesh.elements.len(),
        solver.progress().shots,
        all * 100.0,
        off_light * 100.0
    );
    // Measured 1.68 % and 1.60 % (seeds 1 and 2: 1.64 %, 1.65 % off the light); the accuracy target
    // is 2 %, and off the light the bound keeps what the boundary extrapolation and the strong
    // shots won (1.78 % without them).
    assert!(all < 0.02, "all pixels: {all}");
    assert!(off_light < 0.017, "pixels not seeing the light: {off_light}");
}
