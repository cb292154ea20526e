//! Every real scene in `tests/scenes` loads, solves and renders lit — or is refused with a reason.

use crate::common::{scene_files, SCENE_FILES};
use hemirad::cancel::CancelToken;
use hemirad::pipeline;
use hemirad::scene::{load_file, ImportLimits};
use hemirad::settings::{Caps, Settings};
use hemirad::solver::{Quiet, Solver};

#[test]
fn every_real_scene_solves_and_renders() {
    let files = scene_files();
    assert_eq!(files.len(), SCENE_FILES, "{files:?}");
    // Small settings: this checks every file end to end, not image quality.
    let settings = Settings {
        elements: Some(1500),
        hemicube: Some(16),
        width: Some(40),
        height: Some(30),
        supersample: 1,
        time_limit: Some(2.0),
        ..Settings::default()
    };
    for f in &files {
        let scene = load_file(f, &ImportLimits::default()).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let big = scene.stats.triangles > 200_000;
        let p = pipeline::prepare(scene, &settings, &Caps::default(), 0.0, &CancelToken::new())
            .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let mut solver = Solver::new(&p.model, settings.solver());
        let stop = solver.run(&CancelToken::new(), &mut Quiet);
        let b = solver.display_radiosity();
        assert!(b.iter().all(|v| v.is_finite() && v.min_channel() >= 0.0), "{}", f.display());
        let e = solver.energy();
        if e.emitted.sum() > 0.0 {
            assert!(
                ((e.absorbed + e.escaped + e.unshot).sum() / e.emitted.sum() - 1.0).abs() < 1e-6,
                "{}",
                f.display()
            );
        }
        let img = p.render(&p.model, &b, None);
        assert!(img.pixels.iter().flatten().all(|c| c.is_finite()), "{}", f.display());
        // Every scene is lit at the defaults: by its own light, or by the default sky (unless the
        // time limit cut the first shot short).
        if stop != hemirad::solver::StopReason::TimeLimit || solver.progress().shots > 0 {
            assert!(e.emitted.sum() > 0.0, "{}: nothing lights it", f.display());
            let lit = img.pixels.iter().any(|px| px[3] > 0.0 && px[..3].iter().any(|c| *c > 0.0));
            assert!(lit, "{}: the picture is black", f.display());
        }
        println!(
            "{}: {} elements, {} shots, {}{}",
            f.display(),
            p.model.mesh.elements.len(),
            solver.progress().shots,
            stop.as_str(),
            if big { " (big)" } else { "" }
        );
    }
}
