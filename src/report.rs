//! The JSON report of a solve: what was meshed, how the solve went, where the energy went, and the
//! mean radiosity of every surface. Wire types live here, apart from the core types, so the format
//! can stay stable while internals change.

use crate::color::{Irradiance, Power, Radiosity, Rgb};
use crate::mesh::Side;
use crate::model::Model;
use crate::pipeline::{Prepared, Timings};
use crate::scene::Named;
use crate::settings::Settings;
use crate::solver::{Energy, Progress, StopReason};
use serde::Serialize;

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct NamedRef {
    pub index: usize,
    pub name: Option<String>,
}

impl From<&Named> for NamedRef {
    fn from(n: &Named) -> Self {
        NamedRef { index: n.index, name: n.name.clone() }
    }
}

/// Area-weighted means over one side of a surface.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SideValues {
    /// W/m², RGB.
    pub radiosity: [f64; 3],
    /// W·m⁻²·sr⁻¹, RGB (radiosity / π).
    pub radiance: [f64; 3],
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SurfaceReport {
    pub node: Option<NamedRef>,
    pub mesh: Option<NamedRef>,
    pub primitive: usize,
    /// `null` for glTF's default material.
    pub material: Option<NamedRef>,
    /// m², one side.
    pub area: f64,
    /// Mean over the front side (the solved radiosity, without the ambient estimate).
    pub radiosity: [f64; 3],
    pub radiance: [f64; 3],
    /// The back side of a double-sided surface.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub back: Option<SideValues>,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct TimingsReport {
    pub import: f64,
    /// The time budget's pilot solve (0 without a budget).
    pub plan: f64,
    pub mesh: f64,
    pub solve: f64,
    pub render: f64,
    pub encode: f64,
}

/// Power, W per RGB channel.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct EnergyReport {
    pub emitted: [f64; 3],
    pub absorbed: [f64; 3],
    pub escaped: [f64; 3],
    pub unshot: [f64; 3],
}

/// The picture's size as rendered, pixels.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ImageReport {
    pub width: usize,
    pub height: usize,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SceneReport {
    pub triangles: usize,
    pub faces: usize,
    /// Shooting patches.
    pub patches: usize,
    pub emitters: usize,
    pub cameras: usize,
    /// Edge length the uniform mesh was refined to, metres (`null` if unrefined).
    pub target_edge: Option<f64>,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Report {
    pub elements: usize,
    pub shots: u64,
    pub unshot_fraction: f64,
    pub stop_reason: &'static str,
    pub timings: TimingsReport,
    pub warnings: Vec<String>,
    pub surfaces: Vec<SurfaceReport>,
    /// The settings in force, as the job and the CLI name them.
    pub settings: Settings,
    pub image: ImageReport,
    pub scene: SceneReport,
    pub energy: EnergyReport,
    /// Irradiance the displayed images add for not-yet-shot light (ambient term), W/m² RGB: its
    /// mean over the surface area (the display spreads it where light has been landing).
    pub ambient_irradiance: [f64; 3],
    /// Largest Σ_j F_ij of any shot (≤ 1; 1 in a closed scene).
    pub max_row_sum: f64,
    /// What the time limit chose (the mesh and the hemicube resolution, from a pilot solve), or
    /// `null` when the settings chose them.
    pub budget: Option<crate::budget::Plan>,
}

/// Everything a report is made from.
pub struct ReportInput<'a> {
    pub prepared: &'a Prepared,
    /// The model the radiosity belongs to (the prepared one, or its adaptive refinement).
    pub model: &'a Model,
    pub radiosity: &'a [Radiosity],
    pub progress: Progress,
    pub stop: StopReason,
    pub energy: Energy,
    pub ambient: Irradiance,
    pub max_row_sum: f64,
    pub timings: Timings,
}

impl Report {
    pub fn build(input: &ReportInput<'_>) -> Report {
        let p = input.prepared;
        let mesh = &input.model.mesh;
        let n = mesh.surfaces.len();
        // Per surface and side: Σ A B, Σ A.
        let mut acc = vec![[(Rgb::ZERO, 0.0f64); 2]; n];
        for (e, b) in mesh.elements.iter().zip(input.radiosity) {
            let side = usize::from(e.side == Side::Back);
            let slot = &mut acc[e.surface as usize][side];
            slot.0 += b.0 * e.area;
            slot.1 += e.area;
        }
        let values = |(sum, area): (Rgb, f64)| {
            let b = if area > 0.0 { sum / area } else { Rgb::ZERO };
            SideValues { radiosity: b.to_array(), radiance: Radiosity(b).to_radiance().0.to_array() }
        };
        let surfaces = mesh
            .surfaces
            .iter()
            .zip(&acc)
            .map(|(s, a)| {
                let material = &mesh.materials[s.material];
                let front = values(a[0]);
                SurfaceReport {
                    node: s.source.node.as_ref().map(NamedRef::from),
                    mesh: s.source.mesh.as_ref().map(NamedRef::from),
                    primitive: s.source.primitive,
                    material: material.source.as_ref().map(NamedRef::from),
                    area: s.area,
                    radiosity: front.radiosity,
                    radiance: front.radiance,
                    back: material.double_sided.then(|| values(a[1])),
                }
            })
            .collect();
        let t = input.timings;
        Report {
            elements: mesh.elements.len(),
            shots: input.progress.shots,
            unshot_fraction: input.progress.unshot_fraction,
            stop_reason: input.stop.as_str(),
            timings: TimingsReport {
                import: t.import,
                plan: t.plan,
                mesh: t.mesh,
                solve: t.solve,
                render: t.render,
                encode: t.encode,
            },
            warnings: p.warnings.clone(),
            surfaces,
            settings: p.settings.clone(),
            image: ImageReport { width: p.width, height: p.height },
            scene: SceneReport {
                triangles: p.triangles,
                faces: mesh.faces.len(),
                patches: mesh.patches.len(),
                emitters: p.emitters,
                cameras: p.cameras,
                target_edge: mesh.stats.target_edge.is_finite().then_some(mesh.stats.target_edge),
            },
            energy: EnergyReport {
                emitted: watts(input.energy.emitted),
                absorbed: watts(input.energy.absorbed),
                escaped: watts(input.energy.escaped),
                unshot: watts(input.energy.unshot),
            },
            ambient_irradiance: input.ambient.0.to_array(),
            max_row_sum: input.max_row_sum,
            budget: p.plan.clone(),
        }
    }
}

fn watts(p: Power) -> [f64; 3] {
    p.0.to_array()
}
