//! Cancellation reaches every phase of a job: import, meshing, the acceleration stage, adaptive
//! refinement and the solve (shots, near-field rows, ray-cast rows, point lights).
//!
//! What can be tested without a clock: every phase polls its interrupt check often (a bounded
//! amount of work between two polls), and stops at the first poll after it fires. The latency that
//! follows from those two is measured, not asserted (timings depend on the machine):
//! `cargo test --release --test it cancel -- --ignored --nocapture` cancels a job of 200 000
//! elements in each phase (and the import and meshing of a million-triangle file) and prints how
//! long each took to stop.

use hemirad::cancel::{CancelToken, Interrupted};
use hemirad::mesh::MeshSettings;
use hemirad::model::Model;
use hemirad::pipeline;
use hemirad::scene::{load_slice, load_slice_until, ImportLimits, NoExternal, Scene, SceneError};
use hemirad::settings::{Caps, Settings};
use hemirad::solver::{Quiet, Solver, StopReason};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

fn cornell() -> Scene {
    load_slice(hemirad::DEFAULT_SCENE, &NoExternal, "cornell.gltf", &ImportLimits::default()).unwrap()
}

/// An interrupt check that counts its polls and fires from poll `at` on.
struct Probe {
    polls: AtomicU64,
    at: u64,
}

impl Probe {
    fn new(at: u64) -> Self {
        Probe { polls: AtomicU64::new(0), at }
    }
    fn poll(&self) -> bool {
        self.polls.fetch_add(1, Ordering::SeqCst) + 1 >= self.at
    }
    fn polls(&self) -> u64 {
        self.polls.load(Ordering::SeqCst)
    }
}

/// Meshing and the acceleration stage poll at least once per few thousand elements, and wherever
/// the interrupt fires they stop at that poll (give or take one poll per worker thread still in a
/// parallel loop).
#[test]
fn meshing_stops_at_the_first_poll_after_a_cancel() {
    let scene = cornell();
    let settings = MeshSettings::new(20_000);
    let never = Probe::new(u64::MAX);
    let model = Model::build(&scene, &settings, &|| never.poll()).unwrap();
    let polls = never.polls();
    let elements = model.mesh.elements.len() as u64;
    assert!(polls >= elements / 4096, "{polls} polls for {elements} elements");
    let slack = rayon::current_num_threads() as u64;
    for k in [1, 2, 3, polls / 4, polls / 2, polls - 1, polls] {
        let probe = Probe::new(k.max(1));
        let r = Model::build(&scene, &settings, &|| probe.poll());
        assert!(matches!(r, Err(Interrupted)), "poll {k} of {polls}: not interrupted");
        assert!(probe.polls() <= k.max(1) + slack, "poll {k}: {} polls before stopping", probe.polls());
    }
}

/// The importer polls for every node and primitive.
#[test]
fn import_stops_when_cancelled() {
    let probe = Probe::new(2);
    let r = load_slice_until(hemirad::DEFAULT_SCENE, &NoExternal, "cornell.gltf", &ImportLimits::default(), &|| {
        probe.poll()
    });
    assert!(matches!(r, Err(SceneError::Cancelled { .. })), "{r:?}");
    assert_eq!(probe.polls(), 2);
}

/// A solve stops at the shot after a cancel in every form-factor mode, and adaptive refinement
/// stops inside its rounds: `pipeline::solve` reports `Cancelled` with no shot of the final solve.
#[test]
fn solves_and_refinement_stop_when_cancelled() {
    for ff in ["hemicube", "hybrid", "raycast"] {
        let settings = Settings::from_pairs([("elements", "800".to_owned()), ("form_factors", ff.to_owned())]).unwrap();
        let prepared = pipeline::prepare(cornell(), &settings, &Caps::default(), 0.0, &CancelToken::new()).unwrap();
        let cancel = CancelToken::new();
        cancel.cancel();
        let mut solver = Solver::new(&prepared.model, settings.solver());
        assert_eq!(solver.run(&cancel, &mut Quiet), StopReason::Cancelled, "{ff}");
        assert_eq!(solver.progress().shots, 0);
    }
    let settings = Settings { elements: Some(3000), adaptive: true, ..Settings::default() };
    let prepared = pipeline::prepare(cornell(), &settings, &Caps::default(), 0.0, &CancelToken::new()).unwrap();
    let cancel = CancelToken::new();
    /// Cancels after the first rough shot of the first refinement round.
    struct CancelAfterOneShot(CancelToken);
    impl hemirad::solver::Observer for CancelAfterOneShot {
        fn on_shot(&mut self, _: &Solver<'_>) {
            self.0.cancel();
        }
    }
    let solved = pipeline::solve(&prepared, &cancel, &mut CancelAfterOneShot(cancel.clone()));
    assert_eq!(solved.solution.stop, StopReason::Cancelled);
    assert_eq!(solved.refinement.map(|r| r.rounds), Some(0), "no round finished after the cancel");
    assert_eq!(solved.solution.progress.shots, 0, "the final solve did not start");
}

/// How long each phase of a 200 000-element job takes to stop after a cancel (printed).
#[test]
#[ignore = "a measurement: run with --release -- --ignored --nocapture"]
fn cancel_latency_at_200000_elements() {
    let scene = cornell();
    // Cancels `delay` after the work starts; returns (what happened, seconds from cancel to return).
    fn time_cancel<T>(delay: Duration, work: impl FnOnce(&CancelToken) -> T) -> (T, f64) {
        let cancel = CancelToken::new();
        let fired = std::sync::Mutex::new(None);
        let out = std::thread::scope(|s| {
            s.spawn(|| {
                std::thread::sleep(delay);
                *fired.lock().unwrap() = Some(Instant::now());
                cancel.cancel();
            });
            work(&cancel)
        });
        let stopped = Instant::now();
        let at = fired.lock().unwrap().unwrap_or(stopped);
        (out, stopped.saturating_duration_since(at).as_secs_f64())
    }
    // Import: the 98 spheres of about a million triangles in all, from a binary glTF.
    let spheres =
        crate::common::scenes_dir().join("MetalRoughSpheresNoTextures/glTF-Binary/MetalRoughSpheresNoTextures.glb");
    let bytes = std::fs::read(&spheres).unwrap();
    let limits = ImportLimits::default();
    let started = Instant::now();
    let big = load_slice(&bytes, &NoExternal, "spheres.glb", &limits).unwrap();
    println!("import of {} triangles: {:.3} s uncancelled", big.stats.triangles, started.elapsed().as_secs_f64());
    for delay_ms in [20, 100, 300] {
        let (r, s) = time_cancel(Duration::from_millis(delay_ms), |c| {
            load_slice_until(&bytes, &NoExternal, "spheres.glb", &limits, &|| c.is_cancelled()).map(|_| ())
        });
        println!("import, cancelled after {delay_ms} ms: {r:?}, stopped {s:.3} s later");
    }
    let mesh = MeshSettings::new(200_000);
    for delay_ms in [200, 800, 1500] {
        let (r, s) = time_cancel(Duration::from_millis(delay_ms), |c| {
            Model::build(&big, &mesh, &|| c.is_cancelled()).map(|m| m.mesh.elements.len())
        });
        println!("meshing the spheres, cancelled after {delay_ms} ms: {r:?}, stopped {s:.3} s later");
    }
    for delay_ms in [100, 400, 800, 1500, 3000, 5000] {
        let (r, s) = time_cancel(Duration::from_millis(delay_ms), |c| {
            Model::build(&scene, &mesh, &|| c.is_cancelled()).map(|m| m.mesh.elements.len())
        });
        println!("meshing and acceleration, cancelled after {delay_ms} ms: {r:?}, stopped {s:.3} s later");
    }
    let model = Model::of(&scene, &mesh);
    for ff in ["hybrid", "hemicube", "raycast"] {
        let settings = Settings::from_pairs([("form_factors", ff.to_owned())]).unwrap();
        let (stop, s) =
            time_cancel(Duration::from_millis(1500), |c| Solver::new(&model, settings.solver()).run(c, &mut Quiet));
        println!("{ff} solve of {} elements: {stop:?}, stopped {s:.3} s after the cancel", model.mesh.elements.len());
    }
    let settings = Settings { elements: Some(200_000), adaptive: true, ..Settings::default() };
    let prepared = pipeline::prepare(cornell(), &settings, &Caps::default(), 0.0, &CancelToken::new()).unwrap();
    for delay_ms in [1000, 4000] {
        let (solved, s) = time_cancel(Duration::from_millis(delay_ms), |c| pipeline::solve(&prepared, c, &mut Quiet));
        println!(
            "adaptive job, cancelled after {delay_ms} ms: {:?} after {} rounds, stopped {s:.3} s later",
            solved.solution.stop,
            solved.refinement.map_or(0, |r| r.rounds)
        );
    }
}
