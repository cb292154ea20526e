//! The scene: hemirad's own intermediate representation of what a glTF file describes.
//!
//! Everything here is in world space and SI units (metres, radiance in W·m⁻²·sr⁻¹). A [`Scene`] is a
//! list of [`Surface`]s (one per node × mesh × primitive, already transformed), the [`Material`]s they
//! use, the cameras found in the scene graph, and the warnings collected while reading it. The importer
//! (`gltf`) is the only code that knows about glTF; everything downstream sees only this module.

mod error;
mod gltf;
pub mod ground;
pub mod sky;
pub mod texture;
mod uri;

pub use error::SceneError;
pub use gltf::{load_file, load_slice, load_slice_until, ImportLimits};
pub use sky::Sky;
pub use uri::{DirResolver, MapResolver, NoExternal, Resolve};

use crate::color::{Irradiance, Radiance, Rgb};
use glam::{DVec3, Vec3};

/// The built-in Cornell box, for the unit tests beside the math.
#[cfg(test)]
pub(crate) fn default_scene() -> Scene {
    load_slice(crate::DEFAULT_SCENE, &NoExternal, crate::DEFAULT_SCENE_NAME, &ImportLimits::default())
        .expect("the built-in scene loads")
}

/// Largest diffuse reflectance accepted per channel. A closed scene with ρ = 1 absorbs nothing and the
/// shooting loop could never converge (docs/references.md §6), so higher values are clamped with a warning.
pub const MAX_REFLECTANCE: f64 = 0.999;

/// Coordinates beyond this many metres are treated like non-finite ones: no scene of buildings or
/// products reaches them, and they would wreck the scale every tolerance is measured against.
pub const MAX_COORDINATE: f32 = 1e9;

/// A glTF object reference: its index in the file and its name, if it has one.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Named {
    pub index: usize,
    pub name: Option<String>,
}

impl std::fmt::Display for Named {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.name {
            Some(n) => write!(f, "{} ({n:?})", self.index),
            None => write!(f, "{}", self.index),
        }
    }
}

/// A diffuse material as radiosity sees it.
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    /// `materials[i]` in the file; `None` for glTF's default material.
    pub source: Option<Named>,
    /// Diffuse reflectance ρ per channel, in [0, [`MAX_REFLECTANCE`]].
    pub reflectance: Rgb,
    /// Emitted radiance `L_e` = emissiveFactor × KHR_materials_emissive_strength, W·m⁻²·sr⁻¹.
    pub emission: Radiance,
    /// Radiates and receives on both sides (glTF `doubleSided`).
    pub double_sided: bool,
    /// Textures modulating the reflectance and emission factors.
    pub textures: MaterialTextures,
}

/// A material's textures (glTF `baseColorTexture`, `emissiveTexture`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MaterialTextures {
    pub base_color: Option<texture::TextureRef>,
    pub emissive: Option<texture::TextureRef>,
}

impl Material {
    /// glTF's default material (spec §3.9.6): white, not emissive, single-sided.
    pub fn gltf_default() -> Self {
        Material {
            source: None,
            reflectance: Rgb::splat(MAX_REFLECTANCE),
            emission: Radiance::default(),
            double_sided: false,
            textures: MaterialTextures::default(),
        }
    }

    pub fn is_emitter(&self) -> bool {
        self.emission.0.max_channel() > 0.0
    }

    pub fn label(&self) -> String {
        match &self.source {
            Some(n) => format!("material {n}"),
            None => "the default material".to_owned(),
        }
    }
}

/// Where a surface came from: node × mesh × primitive.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SurfaceSource {
    pub node: Option<Named>,
    pub mesh: Option<Named>,
    pub primitive: usize,
}

impl std::fmt::Display for SurfaceSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if let Some(n) = &self.node {
            write!(f, "node {n}, ")?;
        }
        if let Some(m) = &self.mesh {
            write!(f, "mesh {m}, ")?;
        }
        write!(f, "primitive {}", self.primitive)
    }
}

/// One triangle list in world space with one material.
#[derive(Clone, Debug)]
pub struct Surface {
    pub source: SurfaceSource,
    /// Index into [`Scene::materials`].
    pub material: usize,
    /// World-space vertex positions, metres.
    pub positions: Vec<Vec3>,
    /// World-space unit normals, one per position, when the file gives them.
    pub normals: Option<Vec<Vec3>>,
    /// Counter-clockwise (front-facing) triangles as indices into `positions`; every index is in range.
    pub triangles: Vec<[u32; 3]>,
    /// `TEXCOORD_0` and `TEXCOORD_1`, one per position, where the material's textures use them.
    pub uvs: [Option<Vec<glam::Vec2>>; 2],
}

/// How a camera projects.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Projection {
    /// Vertical field of view in radians; `aspect` = width / height when the file fixes it.
    Perspective { yfov: f32, aspect: Option<f32>, znear: f32 },
    /// Half extents of the view volume in metres.
    Orthographic { xmag: f32, ymag: f32, znear: f32 },
}

/// A `KHR_lights_punctual` point or spot light: a point source of radiant intensity `I`
/// (W/sr per channel; the file's candela, in the same photometric-as-radiometric convention as
/// emissive strength in nits). It lights an element by `E = I cos θ / r²`.
#[derive(Clone, Debug, PartialEq)]
pub struct PointLight {
    pub node: Named,
    pub position: Vec3,
    /// colour × intensity, W/sr.
    pub intensity: Rgb,
    pub spot: Option<Spot>,
}

/// A spot light's cone: full intensity within `inner`, none beyond `outer` (radians from `axis`),
/// smooth in between as the glTF extension prescribes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Spot {
    pub axis: Vec3,
    pub inner: f32,
    pub outer: f32,
}

impl Spot {
    /// The extension's angular attenuation for a unit direction `d` from the light.
    pub fn falloff(&self, d: Vec3) -> f32 {
        let (co, ci) = (self.outer.cos(), self.inner.cos());
        let cd = self.axis.dot(d);
        if ci - co <= 1e-6 {
            return if cd >= co { 1.0 } else { 0.0 };
        }
        let t = ((cd - co) / (ci - co)).clamp(0.0, 1.0);
        t * t
    }
}

/// A `KHR_lights_punctual` directional light: the sun, parallel light from infinitely far away.
///
/// The file gives `intensity` in lux; the pipeline is linear, so `color × intensity` is taken as the
/// irradiance `E⊥` (W/m² per channel) on a surface facing the light, in the same
/// photometric-as-radiometric convention as emissive strength in nits. A surface whose normal makes
/// the angle θ with the way to the light receives `E⊥ cos θ` where it is not in shadow.
#[derive(Clone, Debug, PartialEq)]
pub struct Sun {
    pub node: Named,
    /// Unit direction the light travels: the light node's local −Z in world space.
    pub direction: DVec3,
    /// `E⊥` = colour × intensity, W/m².
    pub irradiance: Irradiance,
}

/// Everything that lights a scene besides its emissive surfaces.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Lights {
    /// Point and spot lights.
    pub points: Vec<PointLight>,
    /// Directional lights.
    pub suns: Vec<Sun>,
    /// The sky, if the scene is lit by one (a job setting, never read from the file).
    pub sky: Option<Sky>,
}

impl Lights {
    /// How many lights there are (the sky counts as one).
    pub fn count(&self) -> usize {
        self.points.len() + self.suns.len() + usize::from(self.sky.is_some())
    }

    pub fn is_empty(&self) -> bool {
        self.count() == 0
    }
}

/// A view of the scene in world space (right-handed; the camera looks along `forward`).
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// The glTF camera (and node) it came from; `None` for a camera hemirad made.
    pub source: Option<Named>,
    pub node: Option<Named>,
    pub eye: Vec3,
    pub forward: Vec3,
    pub up: Vec3,
    pub projection: Projection,
}

impl Camera {
    /// The width / height ratio the camera asks for, if any.
    pub fn aspect(&self) -> Option<f32> {
        match self.projection {
            Projection::Perspective { aspect, .. } => aspect,
            Projection::Orthographic { xmag, ymag, .. } => Some(xmag / ymag),
        }
    }
}

/// Axis-aligned bounds in world space.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    pub min: DVec3,
    pub max: DVec3,
}

impl Bounds {
    pub fn empty() -> Self {
        Bounds { min: DVec3::splat(f64::INFINITY), max: DVec3::splat(f64::NEG_INFINITY) }
    }

    pub fn grow(&mut self, p: DVec3) {
        self.min = self.min.min(p);
        self.max = self.max.max(p);
    }

    pub fn is_empty(&self) -> bool {
        self.min.x.partial_cmp(&self.max.x).is_none_or(|o| o == std::cmp::Ordering::Greater)
    }

    pub fn center(&self) -> DVec3 {
        (self.min + self.max) * 0.5
    }

    /// Length of the diagonal, metres (0 for an empty box).
    pub fn diagonal(&self) -> f64 {
        if self.is_empty() {
            0.0
        } else {
            (self.max - self.min).length()
        }
    }
}

/// What the importer found, for reports and dry runs.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct SceneStats {
    /// Triangles in the scene as instanced by its nodes.
    pub triangles: usize,
    /// Primitives skipped because they are points or lines.
    pub skipped_primitives: usize,
}

/// A scene ready for meshing.
#[derive(Clone, Debug, Default)]
pub struct Scene {
    pub surfaces: Vec<Surface>,
    pub materials: Vec<Material>,
    /// Camera instances in scene-graph order (depth first, children in file order).
    pub cameras: Vec<Camera>,
    /// Decoded images that materials refer to.
    pub textures: Vec<texture::Texture>,
    /// Point, spot and directional lights, and the sky.
    pub lights: Lights,
    pub stats: SceneStats,
    /// Non-fatal problems, in the order they were found.
    pub warnings: Vec<String>,
}

impl Scene {
    /// An empty scene, for building scenes in code (tests, analytic cases).
    pub fn new() -> Self {
        Scene::default()
    }

    /// Adds a material and returns its index.
    pub fn add_material(&mut self, m: Material) -> usize {
        self.materials.push(m);
        self.materials.len() - 1
    }

    /// Adds a triangle list (counter-clockwise front faces) with one material.
    ///
    /// Out-of-range indices are an error here as in the importer.
    pub fn add_surface(
        &mut self,
        name: &str,
        material: usize,
        positions: Vec<Vec3>,
        triangles: Vec<[u32; 3]>,
    ) -> Result<usize, SceneError> {
        if material >= self.materials.len() {
            return Err(SceneError::Invalid(format!("surface {name:?}: no material {material}")));
        }
        let n = positions.len();
        if let Some(t) = triangles.iter().find(|t| t.iter().any(|&i| i as usize >= n)) {
            return Err(SceneError::Invalid(format!("surface {name:?}: triangle {t:?} indexes past its {n} vertices")));
        }
        let index = self.surfaces.len();
        self.stats.triangles += triangles.len();
        self.surfaces.push(Surface {
            source: SurfaceSource {
                node: None,
                mesh: Some(Named { index, name: Some(name.to_owned()) }),
                primitive: 0,
            },
            material,
            positions,
            normals: None,
            triangles,
            uvs: [None, None],
        });
        Ok(index)
    }

    /// World bounds of every vertex that a triangle uses (non-finite and out-of-range positions
    /// ignored).
    pub fn bounds(&self) -> Bounds {
        let mut b = Bounds::empty();
        for s in &self.surfaces {
            for t in &s.triangles {
                for &i in t {
                    let p = s.positions[i as usize];
                    if p.is_finite() && p.abs().max_element() <= MAX_COORDINATE {
                        b.grow(p.as_dvec3());
                    }
                }
            }
        }
        b
    }

    /// The camera to render from: `choice` picks a camera instance by position in [`Scene::cameras`];
    /// without a choice the first perspective camera, else one made to frame the scene.
    pub fn view(&self, choice: Option<usize>) -> Result<Camera, SceneError> {
        match choice {
            Some(i) => {
                self.cameras.get(i).cloned().ok_or(SceneError::NoSuchCamera { index: i, count: self.cameras.len() })
            }
            None => Ok(self
                .cameras
                .iter()
                .find(|c| matches!(c.projection, Projection::Perspective { .. }))
                .cloned()
                .unwrap_or_else(|| self.framing_camera())),
        }
    }

    /// A perspective camera that frames the scene's bounding sphere, looking down at it from the front
    /// right (+x, +y, +z octant), 40° vertical field of view.
    pub fn framing_camera(&self) -> Camera {
        const YFOV_DEG: f32 = 40.0;
        let b = self.bounds();
        let (center, radius) =
            if b.is_empty() { (DVec3::ZERO, 1.0) } else { (b.center(), (b.diagonal() * 0.5).max(1e-6)) };
        let dir = DVec3::new(0.45, 0.35, 1.0).normalize();
        let half = f64::from(YFOV_DEG.to_radians()) * 0.5;
        // Distance at which the bounding sphere fits the narrower (vertical) field, with a 5 % margin.
        let dist = radius * 1.05 / half.sin();
        let eye = center + dir * dist;
        Camera {
            source: None,
            node: None,
            eye: eye.as_vec3(),
            forward: (-dir).as_vec3(),
            up: Vec3::Y,
            projection: Projection::Perspective {
                yfov: YFOV_DEG.to_radians(),
                aspect: None,
                znear: (dist - radius).max(radius * 1e-3) as f32 * 0.5,
            },
        }
    }

    /// Number of surfaces whose material emits, plus the lights (the sky counts as one).
    pub fn emitter_count(&self) -> usize {
        self.surfaces.iter().filter(|s| self.materials[s.material].is_emitter()).count() + self.lights.count()
    }
}
