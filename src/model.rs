//! A scene ready to solve: its mesh, what shooting needs of the mesh, and its lights.
//!
//! This is the hand-over between meshing and the solver: [`Model::build`] runs the meshing stage
//! ([`crate::mesh`]) and the acceleration stage ([`crate::accel`]) in order, and the form-factor row
//! sources, the solver and the renderer read it. It is immutable once built.

use crate::accel::Accel;
use crate::cancel::{Interrupt, Interrupted};
use crate::color::Radiosity;
use crate::mesh::{Mesh, MeshSettings};
use crate::render::shading::Shading;
use crate::scene::{Lights, Scene};
use std::sync::OnceLock;

/// A meshed scene with its acceleration structures and lights.
pub struct Model {
    pub mesh: Mesh,
    pub accel: Accel,
    /// Point, spot and directional lights and the sky: they shoot, but have no elements.
    pub lights: Lights,
    /// Display topology, found at the first render.
    shading: OnceLock<Shading>,
}

impl Model {
    /// Meshes `scene` to `settings` and builds the acceleration stage. `interrupted` is polled
    /// between and inside the stages.
    pub fn build(scene: &Scene, settings: &MeshSettings, interrupted: Interrupt<'_>) -> Result<Model, Interrupted> {
        let mesh = Mesh::build_until(scene, settings, interrupted)?;
        Model::new(mesh, scene.lights.clone(), interrupted)
    }

    /// [`Model::build`] without interruption (so it cannot fail): for tests, benchmarks and tools.
    pub fn of(scene: &Scene, settings: &MeshSettings) -> Model {
        match Model::build(scene, settings, &crate::cancel::never) {
            Ok(m) => m,
            Err(Interrupted) => unreachable!("an interrupt check that never fires interrupted"),
        }
    }

    /// A model of an existing mesh (the acceleration stage is built here).
    pub fn new(mesh: Mesh, lights: Lights, interrupted: Interrupt<'_>) -> Result<Model, Interrupted> {
        let accel = Accel::build(&mesh, interrupted)?;
        Ok(Model { mesh, accel, lights, shading: OnceLock::new() })
    }

    /// The display topology (built once, at the first call).
    pub fn shading(&self) -> &Shading {
        self.shading.get_or_init(|| Shading::new(&self.mesh, self.accel.buried()))
    }

    /// Vertex values for display, one per smoothing group ([`Shading::corner_values`]).
    pub fn corner_values(&self, values: &[Radiosity]) -> Vec<Radiosity> {
        self.shading().corner_values(&self.mesh, values)
    }
}
