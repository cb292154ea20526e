//! A contact sheet of every scene in a folder, rendered at the default settings.
//!
//! ```sh
//! cargo run --release --example contact_sheet -- FOLDER OUT.png [--size 160] [--columns 6] [SETTINGS...]
//! ```
//!
//! Each sub-folder of `FOLDER` is one scene (the sample collections' layout: the first of
//! `glTF-Binary/*.glb`, `glTF/*.gltf`, `glTF-Embedded/*.gltf`, then any `.glb`/`.gltf` in it), and
//! so is each `.glb`/`.gltf` directly in `FOLDER`. Every scene is imported, meshed, solved and
//! rendered at `--size` × `--size` pixels with the job settings that follow (the flags of
//! `hemirad render`; none: the defaults), and its tile goes into the sheet in name order, left to
//! right, top to bottom; a scene that fails to load leaves a dark red tile. A Markdown table on
//! stdout lists, per tile, the scene, what lights it, its element and shot counts and its time
//! from import to picture (one thread count: the machine's).

use clap::Parser;
use hemirad::cancel::CancelToken;
use hemirad::pipeline;
use hemirad::scene::{load_file, ImportLimits};
use hemirad::settings::{Caps, Settings};
use hemirad::solver::Quiet;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Parser)]
struct Args {
    /// The folder of scenes.
    folder: PathBuf,
    /// The sheet to write (PNG).
    out: PathBuf,
    /// Tile size in pixels.
    #[arg(long, default_value_t = 160)]
    size: usize,
    /// Tiles per row.
    #[arg(long, default_value_t = 6)]
    columns: usize,
    #[command(flatten)]
    settings: Settings,
}

/// The one file that stands for scene folder `dir`.
fn scene_file(dir: &Path) -> Option<PathBuf> {
    let listed = |d: &Path, ext: &str| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(d)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case(ext)))
            .collect();
        v.sort();
        v
    };
    let preferred = [("glTF-Binary", "glb"), ("glTF", "gltf"), ("glTF-Embedded", "gltf"), ("", "glb"), ("", "gltf")];
    preferred.iter().find_map(|(sub, ext)| listed(&dir.join(sub), ext).into_iter().next())
}

/// One tile: the scene's picture, or why there is none.
struct Tile {
    name: String,
    rgb: Option<Vec<u8>>,
    row: String,
}

fn render(name: &str, file: &Path, settings: &Settings) -> Tile {
    let start = Instant::now();
    let fail =
        |why: String| Tile {
            name: name.to_owned(), rgb: None, row: format!("| {name} | — | — | — | — | {why} |")
        };
    let scene = match load_file(file, &ImportLimits::default()) {
        Ok(s) => s,
        Err(e) => return fail(format!("not loaded: {e}")),
    };
    let import = start.elapsed().as_secs_f64();
    let prepared = match pipeline::prepare(scene, settings, &Caps::default(), import, &CancelToken::new()) {
        Ok(p) => p,
        Err(e) => return fail(format!("not prepared: {e}")),
    };
    let solved = pipeline::solve(&prepared, &CancelToken::new(), &mut Quiet);
    let image = prepared.render(&solved.model, &solved.display, None);
    let rgb = hemirad::output::to_display_rgb8(&image, &settings.display());
    let seconds = start.elapsed().as_secs_f64();
    let model = &solved.model;
    let own_light = !model.lights.points.is_empty()
        || !model.lights.suns.is_empty()
        || model.mesh.elements.iter().any(|e| e.emission.max_channel() > 0.0);
    let light = match (own_light, model.lights.sky) {
        (true, None) => "its own".to_owned(),
        (true, Some(sky)) => format!("its own + sky {sky}"),
        (false, Some(sky)) => format!("sky {sky} (default)"),
        (false, None) => "none".to_owned(),
    };
    let row = format!(
        "| {name} | {} | {light} | {} | {} | {seconds:.1} s |",
        file.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default(),
        model.mesh.elements.len(),
        solved.solution.progress.shots,
    );
    Tile { name: name.to_owned(), rgb: Some(rgb), row }
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    let settings = Settings { width: Some(args.size), height: Some(args.size), ..args.settings };
    let mut scenes: Vec<(String, PathBuf)> = Vec::new();
    let mut entries: Vec<PathBuf> = match std::fs::read_dir(&args.folder) {
        Ok(d) => d.flatten().map(|e| e.path()).collect(),
        Err(e) => {
            eprintln!("{}: {e}", args.folder.display());
            return std::process::ExitCode::FAILURE;
        }
    };
    entries.sort();
    for p in entries {
        let name = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        if p.is_dir() {
            if let Some(f) = scene_file(&p) {
                scenes.push((name, f));
            }
        } else if p.extension().is_some_and(|x| x.eq_ignore_ascii_case("glb") || x.eq_ignore_ascii_case("gltf")) {
            scenes.push((name, p));
        }
    }
    println!("| scene | file | lit by | elements | shots | time |");
    println!("| --- | --- | --- | --- | --- | --- |");
    let mut tiles = Vec::new();
    for (name, file) in &scenes {
        let tile = render(name, file, &settings);
        println!("{}", tile.row);
        tiles.push(tile);
    }
    let (n, cols) = (args.size, args.columns.max(1));
    let rows = tiles.len().div_ceil(cols);
    let mut sheet = image::RgbImage::new((cols * n) as u32, (rows.max(1) * n) as u32);
    for (k, tile) in tiles.iter().enumerate() {
        let (x0, y0) = ((k % cols) * n, (k / cols) * n);
        for y in 0..n {
            for x in 0..n {
                let px = match &tile.rgb {
                    Some(rgb) if rgb.len() == n * n * 3 => {
                        let i = (y * n + x) * 3;
                        image::Rgb([rgb[i], rgb[i + 1], rgb[i + 2]])
                    }
                    _ => image::Rgb([96, 0, 0]),
                };
                sheet.put_pixel((x0 + x) as u32, (y0 + y) as u32, px);
            }
        }
        eprintln!("tile {k}: {}", tile.name);
    }
    if let Err(e) = sheet.save(&args.out) {
        eprintln!("{}: {e}", args.out.display());
        return std::process::ExitCode::FAILURE;
    }
    std::process::ExitCode::SUCCESS
}
