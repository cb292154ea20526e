//! One render job from settings to images: the part the CLI and the server share.
//!
//! [`prepare`] checks the [`Settings`] against [`Caps`], picks the view, decides the sky, adds the
//! ground, plans the mesh for a time budget ([`crate::budget`]) and builds the model (mesh and
//! acceleration stage); [`solve`] runs it — for adaptive meshing the refinement rounds first,
//! under the same cancellation, time limit and observer as the solve proper — and
//! [`Prepared::render`] makes a picture of any state. Every stage polls the job's cancellation,
//! so a cancel takes effect within a fraction of a second whichever stage is running.

use crate::adaptive::{self, AdaptiveSettings, AdaptiveStats};
use crate::budget::{self, Plan};
use crate::cancel::{CancelToken, Interrupted};
use crate::color::Radiosity;
use crate::mesh::MeshSettings;
use crate::model::Model;
use crate::render::{self, LinearImage, RenderSettings};
use crate::scene::{Camera, Scene, SceneError};
use crate::settings::{Caps, Settings, SettingsError, SkyChoice, DEFAULT_SKY};
use crate::solver::{Observer, Solution, Solver, StopReason};
use std::sync::Arc;
use std::time::{Duration, Instant};
use thiserror::Error;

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
    #[error("cancelled while {0}")]
    Cancelled(&'static str),
}

/// Seconds spent per stage.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Timings {
    pub import: f64,
    /// The time budget's pilot solve ([`crate::budget::plan`]); 0 without one.
    pub plan: f64,
    pub mesh: f64,
    pub solve: f64,
    pub render: f64,
    pub encode: f64,
}

/// A scene meshed and framed, ready to solve.
pub struct Prepared {
    /// The model the solve starts from (for adaptive meshing, the coarse starting mesh).
    pub model: Arc<Model>,
    pub camera: Camera,
    pub width: usize,
    pub height: usize,
    pub settings: Settings,
    pub triangles: usize,
    pub emitters: usize,
    pub cameras: usize,
    /// The scene's camera instances ([`Scene::cameras`]), for outputs that carry them (the baked glTF).
    pub scene_cameras: Vec<Camera>,
    pub warnings: Vec<String>,
    pub timings: Timings,
    /// What the time budget chose, when it chose the mesh (`settings` carries the choices).
    pub plan: Option<Plan>,
}

/// Picks the view, lights the scene with the sky the settings choose and stands it on the ground
/// they ask for, and meshes it — for a time budget, to the element budget and hemicube resolution
/// [`budget::plan`] chooses, which the prepared settings then carry. `import_seconds` is carried
/// into the timings; `cancel` is polled while planning and meshing.
///
/// Under `sky = auto` a scene that brings no light — no emissive surface, no `KHR_lights_punctual`
/// light — is lit by [`DEFAULT_SKY`], with a warning that says so; a scene with any light of its
/// own never is. The view is chosen before the ground is added, so a camera made to frame the
/// scene frames the scene, not its ground.
pub fn prepare(
    mut scene: Scene,
    settings: &Settings,
    caps: &Caps,
    import_seconds: f64,
    cancel: &CancelToken,
) -> Result<Prepared, PipelineError> {
    settings.validate(caps)?;
    let camera = scene.view(settings.camera)?;
    let (width, height) = settings.image_size(&camera, caps);
    if width > caps.max_width || height > caps.max_height {
        return Err(PipelineError::ImageTooLarge {
            width,
            height,
            max_width: caps.max_width,
            max_height: caps.max_height,
        });
    }
    if let Some(reflectance) = settings.ground {
        crate::scene::ground::add_ground(&mut scene, reflectance);
    }
    let t = Instant::now();
    let mut settings = settings.clone();
    // The meshing rules in force, as a stored job writes them (so a later server rebuilds its mesh).
    settings.meshing.get_or_insert(crate::settings::DEFAULT_MESHING);
    let (mut plan_seconds, mut pilot_model) = (0.0, None);
    let plan = if settings.plans_for_time() {
        let light = |model: &mut Model| {
            light_the_sky(model, settings.sky);
        };
        let (plan, model) = budget::plan(&scene, &settings, caps, &light, cancel)
            .map_err(|Interrupted| PipelineError::Cancelled("planning"))?;
        settings.elements = Some(plan.elements);
        settings.hemicube = Some(plan.hemicube);
        (plan_seconds, pilot_model) = (t.elapsed().as_secs_f64(), model);
        Some(plan)
    } else {
        None
    };
    // The budget in force, as the report and a stored job write it (within the caps like any).
    settings.elements.get_or_insert(settings.element_budget());
    settings.validate(caps)?;
    let t = Instant::now();
    let interrupted = || cancel.is_cancelled();
    let mut model = match pilot_model {
        Some(model) => model,
        None => Model::build(&scene, &mesh_settings(&settings), &interrupted)
            .map_err(|Interrupted| PipelineError::Cancelled("meshing"))?,
    };
    let mesh_seconds = t.elapsed().as_secs_f64();
    if model.mesh.elements.is_empty() {
        let why = if scene.stats.triangles == 0 {
            "it contains no triangles".to_owned()
        } else {
            format!("all {} triangle(s) are degenerate or non-finite", scene.stats.triangles)
        };
        return Err(PipelineError::Empty(why));
    }
    let mut warnings = scene.warnings.clone();
    warnings.extend(model.mesh.warnings.iter().cloned());
    warnings.extend(light_the_sky(&mut model, settings.sky));
    Ok(Prepared {
        camera,
        width,
        height,
        settings,
        triangles: scene.stats.triangles,
        emitters: scene.emitter_count() + usize::from(model.lights.sky.is_some()),
        cameras: scene.cameras.len(),
        scene_cameras: scene.cameras,
        warnings,
        timings: Timings { import: import_seconds, plan: plan_seconds, mesh: mesh_seconds, ..Timings::default() },
        plan,
        model: Arc::new(model),
    })
}

/// Gives `model` the sky that `sky` chooses for it; the warning that says what was decided when the
/// scene brings no light of its own.
fn light_the_sky(model: &mut Model, sky: SkyChoice) -> Option<String> {
    // Emission as meshed: an emissive factor under a black emissive texture emits nothing.
    let own_light = !model.lights.is_empty() || model.mesh.elements.iter().any(|e| e.emission.max_channel() > 0.0);
    match sky {
        SkyChoice::Given(sky) => {
            model.lights.sky = Some(sky);
            None
        }
        SkyChoice::Auto if !own_light => {
            model.lights.sky = Some(DEFAULT_SKY);
            Some(format!(
                "the scene brings no light (no emissive surface, no KHR_lights_punctual light): it is lit by a \
                 uniform sky of radiance {DEFAULT_SKY} W/(m² sr); set sky (--sky) to none to turn it off, or to \
                 another sky"
            ))
        }
        SkyChoice::None if !own_light => Some(
            "no surface emits light (emissiveFactor is zero everywhere) and there is no light or sky: the image is black"
                .into(),
        ),
        SkyChoice::Auto | SkyChoice::None => None,
    }
}

/// How the settings mesh: the uniform mesh of the budget, or adaptive meshing's starting mesh.
fn mesh_settings(settings: &Settings) -> MeshSettings {
    let uniform = settings.uniform_mesh();
    if settings.adaptive {
        AdaptiveSettings::default().start(&uniform)
    } else {
        uniform
    }
}

/// What a finished (or stopped) job's solve leaves.
pub struct Solved {
    /// The model the solution belongs to (refined, for adaptive meshing).
    pub model: Arc<Model>,
    pub solution: Solution,
    /// Display radiosity (with the ambient term), W/m², per element of `model`.
    pub display: Vec<Radiosity>,
    /// Largest Σ_j F_ij of any shot of the final solve.
    pub max_row_sum: f64,
    /// What adaptive refinement did, when it ran.
    pub refinement: Option<AdaptiveStats>,
}

/// Solves a prepared job: adaptive refinement first when asked (its rough solves count against the
/// time limit and stop on `cancel`), then the solve proper on the final model. The time limit
/// counts the planning and meshing that [`prepare`] did. `observer` sees every shot and every
/// model.
pub fn solve(prepared: &Prepared, cancel: &CancelToken, observer: &mut dyn Observer) -> Solved {
    let started = Instant::now();
    let mut settings = prepared.settings.solver();
    let spent = Duration::from_secs_f64(prepared.timings.plan + prepared.timings.mesh);
    settings.time_limit = settings.time_limit.map(|t| t.saturating_sub(spent));
    let mut model = prepared.model.clone();
    let mut refinement = None;
    let mut stopped = None;
    if prepared.settings.adaptive {
        let deadline = settings.time_limit.map(|t| started + t);
        let rounds =
            adaptive::refine(&model, &prepared.settings, &AdaptiveSettings::default(), cancel, deadline, observer);
        model = rounds.model;
        refinement = Some(rounds.stats);
        observer.on_model(&model);
        settings.time_limit = settings.time_limit.map(|t| t.saturating_sub(started.elapsed()));
        if rounds.interrupted {
            stopped = Some(if cancel.is_cancelled() { StopReason::Cancelled } else { StopReason::TimeLimit });
        }
    }
    let mut solver = Solver::new(&model, settings);
    let stop = match stopped {
        // Interrupted while refining: the refined model's emission and ambient estimate is the picture.
        Some(stop) => stop,
        None => solver.run(cancel, observer),
    };
    let (solution, display, max_row_sum) = (solver.solution(stop), solver.display_radiosity(), solver.max_row_sum());
    drop(solver);
    Solved { model, solution, display, max_row_sum, refinement }
}

/// The model a finished job's solution belongs to, built again: the prepared one, or for adaptive
/// meshing the refinement replayed (its rough solves are deterministic). Only a job whose
/// refinement its time limit cut short ends on another model; a caller restoring a kept solution
/// checks that its element count matches.
pub fn solved_model(prepared: &Prepared) -> Arc<Model> {
    if !prepared.settings.adaptive {
        return prepared.model.clone();
    }
    let adapt = AdaptiveSettings::default();
    adaptive::refine(&prepared.model, &prepared.settings, &adapt, &CancelToken::new(), None, &mut crate::solver::Quiet)
        .model
}

impl Prepared {
    /// Renders per-element radiosity of `model` (this job's, or its refinement) at the job's size
    /// (or another), from the job's camera.
    pub fn render(&self, model: &Model, radiosity: &[Radiosity], size: Option<(usize, usize)>) -> LinearImage {
        let (width, height) = size.unwrap_or((self.width, self.height));
        render::render(
            model,
            radiosity,
            &self.camera,
            &RenderSettings { width, height, supersample: self.settings.supersample },
        )
    }
}
