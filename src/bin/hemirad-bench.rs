//! `hemirad-bench`: speed against error over hemicube resolution, element budget and stopping
//! threshold, with errors from independent answers (see `hemirad::bench`), plus how the cost of a
//! shot and the memory grow with the element count. Writes a table (stdout), `bench.csv` and
//! `bench.png` (time against error). Run as `cargo run --release --bin hemirad-bench -- [--quick]`.
//!
//! A binary of its own so that the service does not carry the measuring apparatus: the counting
//! allocator below and the plotting crates are linked here and nowhere else.

use anyhow::{Context, Result};
use clap::Parser;
use hemirad::bench::{self, analytic_errors, Case, CaseScene, Errors, Reached, Run};
use hemirad::cancel::CancelToken;
use hemirad::color::Rgb;
use hemirad::formfactor::FormFactors;
use hemirad::metrics::{relative_l2, unlit_pixels};
use hemirad::output::decode_exr;
use hemirad::pipeline;
use hemirad::render::LinearImage;
use hemirad::scene::Scene;
use hemirad::settings::{Caps, Settings};
use peak_alloc::PeakAlloc;
use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Counts heap bytes (two relaxed atomics per allocation; the hot loops do not allocate) so that
/// each run's peak memory can be reported.
#[global_allocator]
static PEAK: PeakAlloc = PeakAlloc;

/// Heap bytes in use now and the peak since the last call; starts a new peak window.
fn heap() -> (usize, usize) {
    let out = (PEAK.current_usage(), PEAK.peak_usage());
    PEAK.reset_peak_usage();
    out
}

fn main() -> std::process::ExitCode {
    match run(BenchArgs::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

#[derive(Parser)]
#[command(
    name = "hemirad-bench",
    version,
    about = "Speed against error: sweep settings over analytic scenes and the Cornell box"
)]
struct BenchArgs {
    /// A short run (about a minute) instead of the full sweep.
    #[arg(long)]
    quick: bool,
    /// Folder for bench.csv and bench.png.
    #[arg(long, default_value = "bench-out")]
    out: PathBuf,
    /// Largest mesh the O(N²) reference solver runs on; bigger Cornell meshes get image error only.
    #[arg(long, default_value_t = 25_000)]
    reference_limit: usize,
    /// Folder with the path-traced Cornell reference (cornell_256.exr, cornell_256_mask.exr).
    #[arg(long)]
    reference_images: Option<PathBuf>,
    /// A Python with Mitsuba 3 installed: times a short path-traced render of the same view and
    /// prints how much faster hemirad reaches each error (tests/pathtrace/README.md).
    #[arg(long)]
    path_tracer: Option<PathBuf>,
    /// Mitsuba variant for `--path-tracer` (`llvm_ad_rgb` is its fastest on CPU; `scalar_rgb` runs
    /// where its LLVM JIT does not).
    #[arg(long, default_value = "llvm_ad_rgb")]
    path_tracer_variant: String,
    /// Samples per pixel of the timed path-traced render: enough that its start-up (the LLVM
    /// variant compiles its kernels) is a small part of the time.
    #[arg(long, default_value_t = 256)]
    path_tracer_spp: u32,
}

/// One line of results: a run's state at one checkpoint.
struct Row {
    case: Case,
    elements: usize,
    patches: usize,
    unshot: f64,
    shots: u64,
    seconds: f64,
    mesh_seconds: f64,
    peak_bytes: usize,
    errors: Errors,
    /// Total seconds to reach 1e-2 and 1e-3 (when the run got there).
    to_1e2: Option<f64>,
    to_1e3: Option<f64>,
}

struct PathTraced {
    image: LinearImage,
    unlit: Vec<bool>,
    /// The reference's own Monte Carlo noise off the light (relative L2, from its `.json`): it adds
    /// in quadrature to every image error measured against it.
    noise: Option<f64>,
}

fn load_reference_images(dir: &Path) -> Option<PathTraced> {
    let read = |n: &str| std::fs::read(dir.join(n)).ok().and_then(|b| decode_exr(&b).ok());
    let image = read("cornell_256.exr")?;
    let unlit = unlit_pixels(&read("cornell_256_mask.exr")?);
    let noise = std::fs::read(dir.join("cornell_256.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| v["noise_rel_l2_full_spp_unlit"].as_f64());
    Some(PathTraced { image, unlit, noise })
}

fn plan(quick: bool) -> (Vec<Case>, Vec<usize>, u64) {
    let c = |scene, elements, patch_elements, hemicube, threshold| Case {
        scene,
        elements,
        patch_elements,
        hemicube,
        threshold,
        max_shots: None,
        randomize: true,
        form_factors: FormFactors::Hybrid,
        overshoot: None,
    };
    let mut cases = Vec::new();
    if quick {
        for e in [2_000, 5_000] {
            for r in [64, 128] {
                cases.push(c(CaseScene::Cornell, e, 16, r, 1e-2));
            }
        }
        cases.push(c(CaseScene::Cornell, 3_500, 1, 100, 0.013));
        cases.push(c(CaseScene::Cornell, 3_500, 16, 100, 0.013));
        for s in [CaseScene::Parallel, CaseScene::Perpendicular] {
            cases.push(c(s, 1_000, 1, 128, 1e-3));
        }
        cases.push(c(CaseScene::Box, 1_000, 16, 64, 1e-2));
        (cases, vec![1_000, 2_000, 5_000, 10_000, 20_000], 40)
    } else {
        for e in [5_000, 20_000, 80_000] {
            for r in [128, 256, 512] {
                cases.push(c(CaseScene::Cornell, e, 16, r, 1e-3));
            }
        }
        cases.push(c(CaseScene::Cornell, 20_000, 1, 128, 1e-2));
        cases.push(c(CaseScene::Cornell, 3_500, 1, 100, 0.013));
        cases.push(c(CaseScene::Cornell, 3_500, 16, 100, 0.013));
        for s in [CaseScene::Parallel, CaseScene::Perpendicular] {
            for r in [64, 128, 256, 512] {
                cases.push(c(s, 2_000, 1, r, 1e-4));
            }
        }
        cases.push(c(CaseScene::Sphere, 5_120, 1, 128, 1e-3));
        cases.push(c(CaseScene::Box, 2_000, 16, 128, 1e-3));
        (cases, vec![1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000, 200_000], 100)
    }
}

fn mb(bytes: usize) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

fn opt(v: Option<f64>, scale: f64, digits: usize) -> String {
    v.map_or_else(|| "-".into(), |x| format!("{:.*}", digits, x * scale))
}

fn run(args: BenchArgs) -> Result<()> {
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let ref_dir = args
        .reference_images
        .clone()
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/pathtrace/reference"));
    let traced = load_reference_images(&ref_dir);
    if traced.is_none() {
        eprintln!("note: no path-traced reference in {}; image errors are skipped", ref_dir.display());
    }
    let (cases, scaling, scaling_shots) = plan(args.quick);
    let mut scenes: HashMap<CaseScene, Scene> = HashMap::new();
    let mut references: HashMap<(usize, usize), (Vec<Rgb>, f64)> = HashMap::new();
    let mut rows = Vec::new();
    let started = Instant::now();

    for case in &cases {
        let scene = scenes.entry(case.scene).or_insert_with(|| case.scene.build());
        let (base, _) = heap();
        let r = bench::run(case, scene);
        let (_, top) = heap();
        let peak_bytes = top.saturating_sub(base);
        // The reference solve for this mesh, once per mesh.
        let reference = if case.scene == CaseScene::Cornell && r.model.mesh.elements.len() <= args.reference_limit {
            let key = (case.elements, case.patch_elements);
            if let std::collections::hash_map::Entry::Vacant(v) = references.entry(key) {
                eprintln!("reference solve on {} elements...", r.model.mesh.elements.len());
                let sol = hemirad::reference::solve(scene, &r.model.mesh);
                eprintln!("  {:.1} s, {} form factors, {} Gauss–Seidel sweeps", sol.seconds, sol.pairs, sol.sweeps);
                v.insert((sol.radiosity, sol.seconds));
            }
            references.get(&key).map(|(b, _)| b.as_slice())
        } else {
            None
        };
        rows.extend(rows_for(case, &r, peak_bytes, reference, traced.as_ref(), scene));
        eprintln!(
            "{} {} elements R {} → {} shots, {:.2} s",
            case.scene.name(),
            r.model.mesh.elements.len(),
            case.hemicube,
            r.shots,
            r.solve_seconds
        );
    }

    // Cost of a shot and memory against element count.
    let cornell = scenes.entry(CaseScene::Cornell).or_insert_with(|| CaseScene::Cornell.build()).clone();
    let mut scale_rows = Vec::new();
    for &e in &scaling {
        let case = Case {
            scene: CaseScene::Cornell,
            elements: e,
            patch_elements: 16,
            hemicube: 128,
            threshold: 1e-9,
            max_shots: Some(scaling_shots),
            randomize: true,
            form_factors: FormFactors::Hybrid,
            overshoot: None,
        };
        let (base, _) = heap();
        let r = bench::run(&case, &cornell);
        let (_, top) = heap();
        let per_shot = r.solve_seconds / r.shots.max(1) as f64;
        scale_rows.push((r.model.mesh.elements.len(), per_shot, top.saturating_sub(base)));
        eprintln!(
            "scaling: {} elements, {:.3} ms per shot, {:.1} MB",
            r.model.mesh.elements.len(),
            per_shot * 1e3,
            mb(top - base)
        );
    }
    let time_exp = bench::fitted_exponent(&scale_rows.iter().map(|&(n, t, _)| (n as f64, t)).collect::<Vec<_>>());
    let mem_exp = bench::fitted_exponent(&scale_rows.iter().map(|&(n, _, m)| (n as f64, m as f64)).collect::<Vec<_>>());

    let pt = match (&args.path_tracer, &traced) {
        (Some(py), Some(t)) => path_tracer_constant(py, &args.path_tracer_variant, args.path_tracer_spp, t)
            .map_err(|e| eprintln!("path tracer: {e:#}"))
            .ok(),
        _ => None,
    };

    // What a time limit buys when it plans the mesh (README, "Time budgets").
    let budgets: Vec<String> = match &traced {
        Some(t) => BUDGETS.iter().map(|&limit| budget_line(&cornell, limit, t)).collect(),
        None => Vec::new(),
    };
    let frontier = match &traced {
        Some(t) => frontier_lines(&cornell, t, frontier_budgets(args.quick), pt)?,
        None => Vec::new(),
    };
    let mut table = format_table(&rows, &scale_rows, time_exp, mem_exp, pt);
    for line in budgets.iter().chain(&frontier) {
        let _ = writeln!(table, "{line}");
    }
    print!("{table}");
    std::fs::write(args.out.join("bench.txt"), &table)?;
    std::fs::write(args.out.join("bench.csv"), csv(&rows, &scale_rows))?;
    plot(&rows, pt.map(|c| (c, args.path_tracer_variant.as_str())), &args.out.join("bench.png"))?;
    eprintln!(
        "bench finished in {:.0} s; wrote {}, bench.csv, bench.png",
        started.elapsed().as_secs_f64(),
        args.out.join("bench.txt").display()
    );
    Ok(())
}

/// The time limits the bench plans the Cornell box for.
const BUDGETS: [f64; 3] = [0.3, 1.0, 3.0];

/// One time limit on the Cornell box at the reference's size, planned by the limit: the mesh and
/// resolution chosen, how the solve ended, the time planning, meshing and solving took, and the
/// error off the light.
fn budget_line(scene: &Scene, limit: f64, traced: &PathTraced) -> String {
    let settings = Settings { width: Some(256), height: Some(256), time_limit: Some(limit), ..Settings::default() };
    let started = Instant::now();
    let prepared = match pipeline::prepare(scene.clone(), &settings, &Caps::default(), 0.0, &CancelToken::new()) {
        Ok(p) => p,
        Err(e) => return format!("time limit {limit} s: {e}"),
    };
    let solved = pipeline::solve(&prepared, &CancelToken::new(), &mut hemirad::solver::Quiet);
    let taken = started.elapsed().as_secs_f64();
    let image = prepared.render(&solved.model, &solved.display, None);
    let error = relative_l2(&image, &traced.image, Some(&traced.unlit)).ok();
    format!(
        "time limit {limit} s: {} elements, hemicube {}, {} after {taken:.2} s, {} off the light",
        solved.model.mesh.elements.len(),
        prepared.settings.hemicube_resolution(),
        solved.solution.stop.as_str(),
        error.map_or_else(|| "no error (the images differ in size)".to_owned(), |e| format!("{:.2} %", 100.0 * e))
    )
}

/// The element budgets of the frontier sweep; each runs at the hemicube resolution a time limit
/// would plan for it, so the sweep follows the planner's pairing.
fn frontier_budgets(quick: bool) -> &'static [usize] {
    if quick {
        &[1_000, 2_000, 4_000, 8_000, 16_000, 32_000]
    } else {
        &[1_000, 1_500, 2_500, 4_000, 6_000, 9_000, 14_000, 20_000, 30_000, 45_000, 80_000]
    }
}

/// The errors off the light at which the frontier is read.
const FRONTIER_ERRORS: [f64; 5] = [0.03, 0.02, 0.015, 0.012, 0.01];

/// Time to reach each of [`FRONTIER_ERRORS`] on the Cornell box at the reference's size: every
/// checkpoint of a sweep of uniform meshes (meshing + solving, both cores), the quickest at or
/// below each error, with the path tracer's time for the same error when it was timed (`pt`:
/// its `e² · t`).
fn frontier_lines(scene: &Scene, traced: &PathTraced, budgets: &[usize], pt: Option<f64>) -> Result<Vec<String>> {
    let defaults = Settings::default();
    let mut states = Vec::new();
    for &n in budgets {
        let hemicube = hemirad::budget::hemicube_for(n, Caps::default().max_hemicube);
        let case = Case {
            scene: CaseScene::Cornell,
            elements: n,
            patch_elements: defaults.patch_elements,
            hemicube,
            threshold: 1e-3,
            max_shots: None,
            randomize: true,
            form_factors: FormFactors::Hybrid,
            overshoot: None,
        };
        let r = bench::run(&case, scene);
        let settings = Settings { width: Some(256), height: Some(256), elements: Some(n), ..defaults.clone() };
        let prepared = pipeline::prepare(scene.clone(), &settings, &Caps::default(), 0.0, &CancelToken::new())?;
        let elements = r.model.mesh.elements.len();
        anyhow::ensure!(
            prepared.model.mesh.elements.len() == elements,
            "the bench and the pipeline meshed {n} elements differently"
        );
        for c in &r.checkpoints {
            let image = prepared.render(&r.model, &c.radiosity, None);
            let error = relative_l2(&image, &traced.image, Some(&traced.unlit))?;
            states.push(Reached { seconds: c.seconds + r.mesh_seconds, error, elements, hemicube, unshot: c.unshot });
        }
        let last = states.last().map_or(0.0, |s| s.error);
        eprintln!("frontier: {elements} elements, R {hemicube}: {:.2} % at the end", 100.0 * last);
    }
    let mut lines = vec![format!(
        "time to reach an error off the light (Cornell box 256², meshing + solving; quickest checkpoint of {} uniform meshes at R ≈ {} √N):",
        budgets.len(),
        hemirad::budget::PIXELS_PER_ROOT
    )];
    let best = states.iter().min_by(|a, b| a.error.total_cmp(&b.error));
    for (target, reached) in FRONTIER_ERRORS.iter().zip(bench::time_to_errors(&states, &FRONTIER_ERRORS)) {
        let path_tracer = pt.map_or_else(String::new, |c| format!("; path tracer {:.1} s", c / (target * target)));
        lines.push(match (reached, best) {
            (Some(s), _) => format!(
                "  {:>4.1} %: {:.2} s ({} elements, R {}, {:.0e} unshot){path_tracer}",
                100.0 * target,
                s.seconds,
                s.elements,
                s.hemicube,
                s.unshot
            ),
            (None, Some(b)) => format!(
                "  {:>4.1} %: not reached (best {:.2} % in {:.2} s, {} elements){path_tracer}",
                100.0 * target,
                100.0 * b.error,
                b.seconds,
                b.elements
            ),
            (None, None) => format!("  {:>4.1} %: not reached", 100.0 * target),
        });
    }
    if let Some(n) = traced.noise {
        lines.push(format!(
            "  (the reference's own noise off the light is {:.2} %: an error e here is about √(e² − {:.2}²) % of hemirad's)",
            100.0 * n,
            100.0 * n
        ));
    }
    Ok(lines)
}

fn rows_for(
    case: &Case,
    r: &Run,
    peak_bytes: usize,
    reference: Option<&[Rgb]>,
    traced: Option<&PathTraced>,
    scene: &Scene,
) -> Vec<Row> {
    let to = |m: f64| r.checkpoints.iter().find(|c| c.unshot <= m * (1.0 + 1e-9)).map(|c| c.seconds + r.mesh_seconds);
    let (to_1e2, to_1e3) = (to(1e-2), to(1e-3));
    // Images are rendered only for the Cornell box at the reference's size.
    let prepared = (case.scene == CaseScene::Cornell && traced.is_some()).then(|| {
        let settings = Settings {
            width: Some(256),
            height: Some(256),
            elements: Some(case.elements),
            patch_elements: case.patch_elements,
            ..Settings::default()
        };
        pipeline::prepare(scene.clone(), &settings, &Caps::default(), 0.0, &CancelToken::new())
    });
    r.checkpoints
        .iter()
        .map(|c| {
            let mut errors = analytic_errors(case.scene, &r.model.mesh, &c.radiosity);
            if let Some(reference) = reference {
                let b: Vec<Rgb> = c.radiosity.iter().map(|v| v.0).collect();
                errors.element = Some(hemirad::reference::element_error(&r.model.mesh, &b, reference));
                errors.surface = Some(hemirad::reference::surface_error(&r.model.mesh, &b, reference));
            }
            if let (Some(Ok(p)), Some(t)) = (&prepared, traced) {
                // Same scene and budget give the same mesh, so the radiosity indexes it directly.
                if p.model.mesh.elements.len() == r.model.mesh.elements.len() {
                    let img = p.render(&r.model, &c.radiosity, None);
                    errors.image_all = relative_l2(&img, &t.image, None).ok();
                    errors.image_unlit = relative_l2(&img, &t.image, Some(&t.unlit)).ok();
                }
            }
            Row {
                case: *case,
                elements: r.model.mesh.elements.len(),
                patches: r.model.mesh.patches.len(),
                unshot: c.unshot,
                shots: c.shots,
                seconds: c.seconds,
                mesh_seconds: r.mesh_seconds,
                peak_bytes,
                errors,
                to_1e2,
                to_1e3,
            }
        })
        .collect()
}

/// `e² · t` of the path tracer (its error falls as spp^-½, so time ∝ 1/e²), measured on a short
/// render against the converged reference.
fn path_tracer_constant(python: &Path, variant: &str, spp: u32, traced: &PathTraced) -> Result<f64> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile_dir()?;
    let out = dir.join("pt.exr");
    let mask = dir.join("pt_mask.exr");
    let t = Instant::now();
    let status = std::process::Command::new(python)
        .current_dir(root)
        .args(["tests/pathtrace/render_reference.py", "scenes/cornell.gltf", "--mask-spp", "1", "--variant", variant])
        .args(["--spp", &spp.to_string(), "--pass-spp", &spp.to_string()])
        .arg("--out")
        .arg(&out)
        .arg("--mask")
        .arg(&mask)
        .status()
        .context("cannot run the path tracer")?;
    let wall = t.elapsed().as_secs_f64();
    anyhow::ensure!(status.success(), "the path tracer failed");
    let img = decode_exr(&std::fs::read(&out)?)?;
    let e = relative_l2(&img, &traced.image, Some(&traced.unlit))?;
    // Keep the scene loading out: what scales with spp is the render itself.
    let json: serde_json::Value = std::fs::read(out.with_extension("json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default();
    let seconds = json["render_seconds"].as_f64().unwrap_or(wall);
    eprintln!("path tracer ({variant}): {spp} spp in {seconds:.2} s, {:.2} % error off the light", e * 100.0);
    Ok(e * e * seconds)
}

fn tempfile_dir() -> Result<PathBuf> {
    let d = std::env::temp_dir().join(format!("hemirad-bench-{}", std::process::id()));
    std::fs::create_dir_all(&d)?;
    Ok(d)
}

fn format_table(
    rows: &[Row],
    scale: &[(usize, f64, usize)],
    time_exp: Option<f64>,
    mem_exp: Option<f64>,
    pt: Option<f64>,
) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<13} {:>7} {:>6} {:>4} {:>8} {:>7} {:>8} {:>8} {:>8} {:>10} {:>8} {:>8} {:>8} {:>8} {:>8}{}",
        "scene",
        "elems",
        "patch",
        "R",
        "unshot",
        "shots",
        "solve s",
        "t(1e-2)",
        "t(1e-3)",
        "Melem-sh/s",
        "peak MB",
        "elem %",
        "surf %",
        "img %",
        "unlit %",
        if pt.is_some() { "  PT/hemirad" } else { "" }
    );
    for r in rows {
        let eshots = r.elements as f64 * r.shots as f64 / r.seconds.max(1e-9) / 1e6;
        let ratio = match (pt, r.errors.image_unlit) {
            (Some(c), Some(e)) if e > 0.0 => format!("  {:>10.1}×", c / (e * e) / (r.seconds + r.mesh_seconds)),
            _ => String::new(),
        };
        let _ = writeln!(
            s,
            "{:<13} {:>7} {:>6} {:>4} {:>8.1e} {:>7} {:>8.2} {:>8} {:>8} {:>10.1} {:>8.1} {:>8} {:>8} {:>8} {:>8}{}",
            r.case.scene.name(),
            r.elements,
            r.patches,
            r.case.hemicube,
            r.unshot,
            r.shots,
            r.seconds,
            opt(r.to_1e2, 1.0, 2),
            opt(r.to_1e3, 1.0, 2),
            eshots,
            mb(r.peak_bytes),
            opt(r.errors.element, 100.0, 2),
            opt(r.errors.surface, 100.0, 2),
            opt(r.errors.image_all, 100.0, 2),
            opt(r.errors.image_unlit, 100.0, 2),
            ratio
        );
    }
    let _ = writeln!(s, "\ncost against element count (Cornell box, R 128, 16 elements per patch):");
    let _ = writeln!(s, "{:>9} {:>12} {:>10}", "elements", "ms per shot", "peak MB");
    for (n, t, m) in scale {
        let _ = writeln!(s, "{:>9} {:>12.3} {:>10.1}", n, t * 1e3, mb(*m));
    }
    let _ = writeln!(
        s,
        "fitted exponents: time per shot ∝ N^{}, memory ∝ N^{}",
        opt(time_exp, 1.0, 2),
        opt(mem_exp, 1.0, 2)
    );
    let _ = writeln!(
        s,
        "errors: elem = area-weighted relative RMS of element radiosity, surf = worst surface mean (both against the\nanalytic answer or the reference solver on the same mesh); img/unlit = relative L2 of the 256² image against a\npath tracer over all pixels / over pixels not seeing the light. Times include meshing."
    );
    s
}

fn csv(rows: &[Row], scale: &[(usize, f64, usize)]) -> String {
    let mut s = String::from(
        "kind,scene,elements,patches,hemicube,threshold,unshot,shots,solve_seconds,mesh_seconds,seconds_to_1e-2,seconds_to_1e-3,element_shots_per_second,peak_bytes,element_error,surface_error,image_error_all,image_error_unlit\n",
    );
    let f = |v: Option<f64>| v.map_or_else(String::new, |x| format!("{x:.6e}"));
    for r in rows {
        let _ = writeln!(
            s,
            "run,{},{},{},{},{},{:.6e},{},{:.6},{:.6},{},{},{:.6e},{},{},{},{},{}",
            r.case.scene.name(),
            r.elements,
            r.patches,
            r.case.hemicube,
            r.case.threshold,
            r.unshot,
            r.shots,
            r.seconds,
            r.mesh_seconds,
            f(r.to_1e2),
            f(r.to_1e3),
            r.elements as f64 * r.shots as f64 / r.seconds.max(1e-9),
            r.peak_bytes,
            f(r.errors.element),
            f(r.errors.surface),
            f(r.errors.image_all),
            f(r.errors.image_unlit)
        );
    }
    for (n, t, m) in scale {
        let _ = writeln!(s, "scaling,cornell,{n},,128,,,,{t:.6e},,,,,{m},,,,");
    }
    s
}

/// A plotted line: elements, hemicube resolution, elements per patch.
type SeriesKey = (usize, usize, usize);

/// Embedded so the plot draws the same everywhere (DejaVu Sans; licence beside it in benches/assets).
const FONT: &[u8] = include_bytes!("../../benches/assets/DejaVuSans.ttf");

fn plot(rows: &[Row], pt: Option<(f64, &str)>, path: &Path) -> Result<()> {
    use plotters::prelude::*;
    use plotters::style::register_font;
    let _ = register_font("sans-serif", FontStyle::Normal, FONT);
    let (w, h) = (1000u32, 700u32);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        // Cornell runs with an image error: one line per (elements, R, patch) through its checkpoints.
        let mut series: Vec<(SeriesKey, Vec<(f64, f64)>)> = Vec::new();
        for r in rows.iter().filter(|r| r.case.scene == CaseScene::Cornell) {
            let err = r.errors.image_unlit.or(r.errors.element);
            let Some(e) = err else { continue };
            let key = (r.elements, r.case.hemicube, r.case.patch_elements);
            let t = r.seconds + r.mesh_seconds;
            match series.iter_mut().find(|(k, _)| *k == key) {
                Some((_, v)) => v.push((t, e * 100.0)),
                None => series.push((key, vec![(t, e * 100.0)])),
            }
        }
        let all: Vec<(f64, f64)> = series.iter().flat_map(|(_, v)| v.iter().copied()).collect();
        let (tmin, tmax) = all.iter().fold((f64::INFINITY, 0.0f64), |a, p| (a.0.min(p.0), a.1.max(p.0)));
        let (emin, emax) = all.iter().fold((f64::INFINITY, 0.0f64), |a, p| (a.0.min(p.1), a.1.max(p.1)));
        if all.is_empty() {
            root.present().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        } else {
            let mut chart = ChartBuilder::on(&root)
                .caption(
                    "Cornell box: error against time (relative L2 off the light, vs path tracer)",
                    ("sans-serif", 22),
                )
                .margin(20)
                .x_label_area_size(45)
                .y_label_area_size(60)
                .build_cartesian_2d(
                    (tmin * 0.5..tmax * 2.0).log_scale(),
                    (emin * 0.7..(emax * 1.5).max(emin * 2.0)).log_scale(),
                )
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            chart
                .configure_mesh()
                .x_desc("seconds (meshing + solve)")
                .y_desc("error %")
                .label_style(("sans-serif", 15))
                .draw()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            for (i, ((n, r, k), pts)) in series.iter().enumerate() {
                let color = Palette99::pick(i).to_rgba();
                chart
                    .draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?
                    .label(format!("{n} elements, R {r}, {k}/patch"))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            }
            if let Some((c, variant)) = pt {
                // e = sqrt(c / t) for the path tracer.
                // Only where it is inside the chart: plotters draws points outside it on the border.
                let top = (emax * 1.5).max(emin * 2.0);
                let line: Vec<(f64, f64)> = (0..200)
                    .map(|i| tmin * 0.5 * (tmax * 4.0 / tmin).powf(i as f64 / 199.0))
                    .map(|t| (t, (c / t).sqrt() * 100.0))
                    .filter(|&(_, e)| e <= top)
                    .collect();
                chart
                    .draw_series(LineSeries::new(line, BLACK.stroke_width(2)))
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?
                    .label(format!("path tracer (Mitsuba 3 {variant}, 2 threads)"))
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(2)));
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerLeft)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .draw()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            root.present().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        }
    }
    let img = image::RgbImage::from_raw(w, h, buf).context("plot buffer")?;
    img.save(path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
