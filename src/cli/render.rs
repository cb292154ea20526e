//! `hemirad render`: solve one scene offline and write images and a report.

use anyhow::{bail, Context, Result};
use clap::Args;
use hemirad::bake;
use hemirad::cancel::CancelToken;
use hemirad::output::{self, Format};
use hemirad::pipeline::{self, Timings};
use hemirad::report::ReportInput;
use hemirad::scene::{self, ImportLimits, NoExternal, Scene};
use hemirad::settings::{Caps, Settings};
use hemirad::solver::{Observer, Solver};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(Args)]
pub struct RenderArgs {
    /// A .gltf or .glb file; without one, the built-in Cornell box.
    scene: Option<PathBuf>,
    /// File to write; the extension picks the format (.png, .exr, .json for the report, .glb for the
    /// baked scene, or .gltf for it with a .bin of the same name beside it). Repeatable.
    /// Default: <scene name>.png and <scene name>.exr in the current folder.
    #[arg(short, long = "output")]
    outputs: Vec<PathBuf>,
    /// Write the JSON report here.
    #[arg(long)]
    report: Option<PathBuf>,
    #[command(flatten)]
    settings: Settings,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// No progress bar or summary.
    #[arg(short, long)]
    quiet: bool,
}

/// Draws a progress bar while solving (only on a terminal).
struct Bar {
    bar: ProgressBar,
    threshold: f64,
    last: Instant,
}

impl Observer for Bar {
    fn on_shot(&mut self, solver: &Solver<'_>) {
        if self.last.elapsed() < Duration::from_millis(50) {
            return;
        }
        self.last = Instant::now();
        let p = solver.progress();
        // Progress on a log scale from "all unshot" to the threshold.
        let done =
            if p.unshot_fraction > 0.0 { (p.unshot_fraction.ln() / self.threshold.ln()).clamp(0.0, 1.0) } else { 1.0 };
        self.bar.set_position((done * 1000.0) as u64);
        self.bar.set_message(format!("{} shots, unshot {:.3} %", p.shots, p.unshot_fraction * 100.0));
    }
}

pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().with_context(|| format!("{} is not a file name", path.display()))?;
    let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

pub fn run(args: RenderArgs) -> Result<()> {
    if let Some(n) = args.threads {
        if n == 0 {
            bail!("--threads must be at least 1");
        }
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().context("cannot start worker threads")?;
    }
    let settings = &args.settings;
    let caps = Caps::default();
    settings.validate(&caps).map_err(|e| anyhow::anyhow!("invalid setting {e}"))?;
    let outputs = output_paths(&args)?;

    let t = Instant::now();
    let limits = ImportLimits::default();
    let scene: Scene = match &args.scene {
        Some(path) => scene::load_file(path, &limits)?,
        None => scene::load_slice(hemirad::DEFAULT_SCENE, &NoExternal, hemirad::DEFAULT_SCENE_NAME, &limits)?,
    };
    let import_seconds = t.elapsed().as_secs_f64();
    let cancel = CancelToken::new();
    let prepared = pipeline::prepare(scene, settings, &caps, import_seconds, &cancel)?;
    let show = !args.quiet && std::io::stderr().is_terminal();
    if !args.quiet {
        for w in &prepared.warnings {
            eprintln!("warning: {w}");
        }
        if let Some(plan) = &prepared.plan {
            eprintln!(
                "time limit {} s: element budget {}, hemicube {}, predicted {:.2} s of meshing and solving \
                 (from a pilot solve of {} elements, {} shots in {:.3} s)",
                plan.time_limit,
                plan.elements,
                plan.hemicube,
                plan.predicted_seconds,
                plan.pilot.elements,
                plan.pilot.shots,
                plan.pilot.mesh_seconds + plan.pilot.solve_seconds
            );
        }
    }

    let bar = ProgressBar::new(1000);
    if show {
        bar.set_style(
            ProgressStyle::with_template("{spinner} solving [{elapsed_precise}] {wide_bar} {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
    } else {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut observer = Bar { bar, threshold: settings.threshold, last: Instant::now() };
    let t = Instant::now();
    let solved = pipeline::solve(&prepared, &cancel, &mut observer);
    let solve_seconds = t.elapsed().as_secs_f64();
    observer.bar.finish_and_clear();

    let s = &solved.solution;
    let state = ReportInput {
        prepared: &prepared,
        model: &solved.model,
        radiosity: &s.radiosity,
        progress: s.progress,
        stop: s.stop,
        energy: s.energy,
        ambient: s.ambient,
        max_row_sum: solved.max_row_sum,
        timings: Timings { solve: solve_seconds, ..prepared.timings },
    };
    let view = output::View { width: prepared.width, height: prepared.height, display: settings.display() };
    let mut frame = output::Frame::new(state, true, &solved.display, view);
    let t = Instant::now();
    if outputs.iter().any(|(_, f)| matches!(f, Target::Format(f) if f.spec().sized)) {
        frame.picture();
    }
    frame.state.timings.render = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut encoded = Vec::new();
    for (path, target) in &outputs {
        match target {
            Target::Format(format) => encoded.push((path.clone(), format.encode(&frame)?)),
            Target::Gltf => {
                let bin = path.with_extension("bin");
                let name = bin.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                let (json, bytes) = bake::bake(&frame)?.gltf(&name)?;
                encoded.push((path.clone(), json));
                encoded.push((bin, bytes));
            }
        }
    }
    frame.state.timings.encode = t.elapsed().as_secs_f64();
    for (path, bytes) in &encoded {
        write_atomically(path, bytes)?;
    }
    if let Some(path) = &args.report {
        write_atomically(path, &Format::REPORT.encode(&frame)?)?;
    }
    if !args.quiet {
        eprintln!(
            "{} elements, {} shots in {:.2} s ({}, unshot {:.3} %); wrote {}",
            solved.model.mesh.elements.len(),
            s.progress.shots,
            solve_seconds,
            s.stop.as_str(),
            s.progress.unshot_fraction * 100.0,
            outputs.iter().map(|(p, _)| p.display().to_string()).collect::<Vec<_>>().join(", ")
        );
    }
    Ok(())
}

/// What one `-o` names: a registered output format, or the baked scene as a `.gltf` document and
/// the `.bin` it refers to (two files, which only the CLI writes; the service serves the `.glb`).
enum Target {
    Format(Format),
    Gltf,
}

impl Target {
    fn of(path: &Path) -> Result<Target> {
        if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("gltf")) {
            return Ok(Target::Gltf);
        }
        Format::from_path(path).map(Target::Format).with_context(|| format!("output {} (or .gltf)", path.display()))
    }
}

/// The files to write with their formats: the ones given, else `<scene>.png` and `<scene>.exr`.
fn output_paths(args: &RenderArgs) -> Result<Vec<(PathBuf, Target)>> {
    let paths = if args.outputs.is_empty() {
        let stem = match &args.scene {
            Some(p) => p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "render".into()),
            None => "cornell".into(),
        };
        vec![PathBuf::from(format!("{stem}.png")), PathBuf::from(format!("{stem}.exr"))]
    } else {
        args.outputs.clone()
    };
    paths.into_iter().map(|p| Target::of(&p).map(|t| (p, t))).collect()
}
