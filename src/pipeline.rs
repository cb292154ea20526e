//! One render job from settings to images: the part the CLI and the server share.
//!
//! `JobSettings` are validated against `Caps` in one place, so both front ends reject the same
//! things with the same words. [`prepare`] turns a scene into a mesh and a view; the caller runs the
//! [`Solver`](crate::solver::Solver) with its own observer (progress bar, HTTP snapshots) and then
//! renders with [`Prepared::render`].

use crate::color::Rgb;
use crate::mesh::{Mesh, MeshSettings};
use crate::output::{Display, Exposure, ToneMap};
use crate::render::{self, LinearImage, RenderSettings};
use crate::scene::{Camera, Scene, SceneError};
use crate::solver::{FormFactors, SolverSettings, DEFAULT_HEMICUBE, DEFAULT_THRESHOLD};
use std::time::{Duration, Instant};
use thiserror::Error;

/// Default element budget.
pub const DEFAULT_ELEMENTS: usize = 20_000;
/// Default image width when neither size is given, pixels.
pub const DEFAULT_WIDTH: usize = 512;

/// Everything a job can set. `None` sizes follow the camera's aspect ratio (default width 512).
#[derive(Clone, Debug, PartialEq)]
pub struct JobSettings {
    pub width: Option<usize>,
    pub height: Option<usize>,
    pub elements: usize,
    /// Elements per shooting patch.
    pub patch_elements: usize,
    pub hemicube: usize,
    pub threshold: f64,
    pub max_shots: Option<u64>,
    /// Seconds.
    pub time_limit: Option<f64>,
    pub camera: Option<usize>,
    pub supersample: usize,
    pub exposure: Exposure,
    pub tonemap: ToneMap,
    /// Random hemicube rotation and eye placement per shot (seeded).
    pub randomize: bool,
    pub seed: u64,
    pub form_factors: FormFactors,
    /// Refine where the direct light changes sharply instead of meshing uniformly.
    pub adaptive: bool,
    /// Overshooting factor ω (`None`: from the mean reflectance; 1: off).
    pub overshoot: Option<f64>,
}

impl Default for JobSettings {
    fn default() -> Self {
        JobSettings {
            width: None,
            height: None,
            elements: DEFAULT_ELEMENTS,
            patch_elements: crate::mesh::DEFAULT_ELEMENTS_PER_PATCH,
            hemicube: DEFAULT_HEMICUBE,
            threshold: DEFAULT_THRESHOLD,
            max_shots: None,
            time_limit: None,
            camera: None,
            supersample: render::DEFAULT_SUPERSAMPLE,
            exposure: Exposure::Auto,
            tonemap: ToneMap::Aces,
            randomize: true,
            seed: 0,
            form_factors: FormFactors::Hybrid,
            adaptive: false,
            overshoot: None,
        }
    }
}

/// Upper bounds on settings (the server's are configurable; the CLI uses the defaults).
#[derive(Clone, Debug, PartialEq)]
pub struct Caps {
    pub max_width: usize,
    pub max_height: usize,
    pub max_elements: usize,
    pub max_hemicube: usize,
    pub max_supersample: usize,
}

impl Default for Caps {
    fn default() -> Self {
        Caps { max_width: 16384, max_height: 16384, max_elements: 5_000_000, max_hemicube: 2048, max_supersample: 16 }
    }
}

/// A setting that is out of range, with the reason.
#[derive(Debug, Error, PartialEq)]
#[error("{name}: {reason}")]
pub struct SettingsError {
    pub name: &'static str,
    pub reason: String,
}

fn bad(name: &'static str, reason: String) -> SettingsError {
    SettingsError { name, reason }
}

impl JobSettings {
    pub fn validate(&self, caps: &Caps) -> Result<(), SettingsError> {
        let in_range = |name: &'static str, v: usize, lo: usize, hi: usize| {
            if v < lo || v > hi {
                Err(bad(name, format!("{v} is outside {lo}..={hi}")))
            } else {
                Ok(())
            }
        };
        if let Some(w) = self.width {
            in_range("width", w, 1, caps.max_width)?;
        }
        if let Some(h) = self.height {
            in_range("height", h, 1, caps.max_height)?;
        }
        in_range("elements", self.elements, 1, caps.max_elements)?;
        in_range("patch_elements", self.patch_elements, 1, 64)?;
        in_range("hemicube", self.hemicube, 2, caps.max_hemicube)?;
        if !self.hemicube.is_multiple_of(2) {
            return Err(bad("hemicube", format!("{} must be even (side faces are half a face high)", self.hemicube)));
        }
        in_range("supersample", self.supersample, 1, caps.max_supersample)?;
        if !(self.threshold.is_finite() && self.threshold > 0.0 && self.threshold < 1.0) {
            return Err(bad("threshold", format!("{} must be a fraction in (0, 1)", self.threshold)));
        }
        if let Some(t) = self.time_limit {
            if !(t.is_finite() && t > 0.0 && t < 1e9) {
                return Err(bad("time_limit", format!("{t} must be a positive number of seconds")));
            }
        }
        if let Some(w) = self.overshoot {
            if !(w.is_finite() && (1.0..=1.9).contains(&w)) {
                return Err(bad("overshoot", format!("{w} must be in 1..=1.9 (1 turns overshooting off)")));
            }
        }
        if let Exposure::Ev(ev) = self.exposure {
            if !(ev.is_finite() && ev.abs() <= 64.0) {
                return Err(bad("exposure", format!("{ev} must be `auto` or stops in -64..=64")));
            }
        }
        Ok(())
    }

    pub fn solver(&self) -> SolverSettings {
        SolverSettings {
            hemicube: self.hemicube,
            threshold: self.threshold,
            max_shots: self.max_shots,
            time_limit: self.time_limit.map(Duration::from_secs_f64),
            randomize: self.randomize,
            seed: self.seed,
            form_factors: self.form_factors,
            overshoot: self.overshoot,
            ..SolverSettings::default()
        }
    }

    pub fn display(&self) -> Display {
        Display { exposure: self.exposure, tonemap: self.tonemap }
    }

    /// Image size: explicit sizes win; a missing one follows the camera's aspect (1:1 if none).
    pub fn image_size(&self, camera: &Camera) -> (usize, usize) {
        let aspect = f64::from(camera.aspect().unwrap_or(1.0)).clamp(1e-3, 1e3);
        match (self.width, self.height) {
            (Some(w), Some(h)) => (w, h),
            (Some(w), None) => (w, ((w as f64 / aspect).round() as usize).max(1)),
            (None, Some(h)) => (((h as f64 * aspect).round() as usize).max(1), h),
            (None, None) => (DEFAULT_WIDTH, ((DEFAULT_WIDTH as f64 / aspect).round() as usize).max(1)),
        }
    }
}

/// Why a job could not start.
#[derive(Debug, Error)]
pub enum PipelineError {
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error(transparent)]
    Settings(#[from] SettingsError),
    #[error("the scene has no surfaces to light ({0})")]
    Empty(String),
    #[error("image {width}×{height} exceeds the limit of {max_width}×{max_height}")]
    ImageTooLarge { width: usize, height: usize, max_width: usize, max_height: usize },
}

/// Seconds spent per stage.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Timings {
    pub import: f64,
    pub mesh: f64,
    pub solve: f64,
    pub render: f64,
    pub encode: f64,
}

/// A scene meshed and framed, ready to solve.
pub struct Prepared {
    pub mesh: Mesh,
    pub camera: Camera,
    pub width: usize,
    pub height: usize,
    pub settings: JobSettings,
    pub triangles: usize,
    pub emitters: usize,
    pub cameras: usize,
    pub warnings: Vec<String>,
    pub timings: Timings,
}

/// Meshes `scene` and picks the view. `import_seconds` is carried into the timings.
pub fn prepare(
    scene: Scene,
    settings: &JobSettings,
    caps: &Caps,
    import_seconds: f64,
) -> Result<Prepared, PipelineError> {
    settings.validate(caps)?;
    let camera = scene.view(settings.camera)?;
    let (width, height) = settings.image_size(&camera);
    if width > caps.max_width || height > caps.max_height {
        return Err(PipelineError::ImageTooLarge {
            width,
            height,
            max_width: caps.max_width,
            max_height: caps.max_height,
        });
    }
    let t = Instant::now();
    let mesh_settings =
        MeshSettings { elements_per_patch: settings.patch_elements, ..MeshSettings::new(settings.elements) };
    let mesh = if settings.adaptive {
        crate::adaptive::build(
            &scene,
            &mesh_settings,
            &settings.solver(),
            &crate::adaptive::AdaptiveSettings::default(),
        )
        .0
    } else {
        Mesh::build(&scene, &mesh_settings)
    };
    let mesh_seconds = t.elapsed().as_secs_f64();
    if mesh.elements.is_empty() {
        let why = if scene.stats.triangles == 0 {
            "it contains no triangles".to_owned()
        } else {
            format!("all {} triangle(s) are degenerate or non-finite", scene.stats.triangles)
        };
        return Err(PipelineError::Empty(why));
    }
    let mut warnings = scene.warnings.clone();
    warnings.extend(mesh.warnings.iter().cloned());
    let emitters = scene.emitter_count();
    if !mesh.elements.iter().any(|e| e.emission.max_channel() > 0.0) {
        warnings.push("no surface emits light (emissiveFactor is zero everywhere): the image is black".into());
    }
    Ok(Prepared {
        camera,
        width,
        height,
        settings: settings.clone(),
        triangles: scene.stats.triangles,
        emitters,
        cameras: scene.cameras.len(),
        warnings,
        timings: Timings { import: import_seconds, mesh: mesh_seconds, ..Timings::default() },
        mesh,
    })
}

impl Prepared {
    /// Renders element radiosity at the job's size (or another).
    pub fn render(&self, radiosity: &[Rgb], size: Option<(usize, usize)>) -> LinearImage {
        let (width, height) = size.unwrap_or((self.width, self.height));
        render::render(
            &self.mesh,
            radiosity,
            &self.camera,
            &RenderSettings { width, height, supersample: self.settings.supersample },
        )
    }
}
