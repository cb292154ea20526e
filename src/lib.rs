//! hemirad: progressive-refinement hemicube radiosity for glTF 2.0 scenes.
//!
//! The modules follow the data, in the order a photon meets them:
//!
//! * [`scene`] — glTF import into hemirad's scene IR (world-space triangles, diffuse materials,
//!   cameras); all URI and buffer handling is ours and safe for uploads.
//! * [`mesh`] — welding, cleaning and conforming refinement into elements (one per radiating side).
//! * [`accel`] — what shooting needs of the mesh, built once after it: the BVH for shadow rays, the
//!   hemicube's draw list, the near-field grid and the buried flags; [`model`] bundles the mesh,
//!   this stage and the lights.
//! * [`raster`] — clipping and watertight fixed-point scan conversion, shared by the hemicube and
//!   the camera.
//! * [`formfactor`] — row sources: one row of `F_ij` per shot, from a hemicube ([`hemicube`]: exact
//!   delta form factors and the five-face item buffer), the hybrid near field, ray casting, or a
//!   point light.
//! * [`solver`] — progressive refinement (shooting) in power form, with an observer for progress and
//!   snapshots, cancellation and limits; no IO. [`adaptive`] refines the mesh by rounds of solves.
//! * [`render`] — Gouraud rendering of element radiosity from a camera, supersampled; [`output`]
//!   turns it into EXR (linear radiance) or PNG (tone-mapped sRGB).
//! * [`pipeline`] and [`report`] — settings, validation and the JSON report shared by the CLI and
//!   the server.
//! * [`analytic`] — exact form factors used to check the rest; [`reference`] — an independent
//!   solver; [`bench`] — the benchmark's cases.
//!
//! Units: radiance `L` (W·m⁻²·sr⁻¹) is what glTF emission and image pixels hold; radiosity `B = πL`
//! (W/m²) is what the solver moves; power `Φ = B·A` (W) is what it conserves. See [`color`].

pub mod accel;
pub mod adaptive;
pub mod analytic;
pub mod bake;
pub mod bench;
pub mod budget;
pub mod cancel;
pub mod color;
pub mod formfactor;
pub mod hemicube;
pub mod mesh;
pub mod metrics;
pub mod model;
pub mod output;
pub mod pipeline;
pub mod raster;
pub mod reference;
pub mod render;
pub mod report;
pub mod scene;
pub mod server;
pub mod settings;
pub mod solver;

/// The shipped Cornell box (`scenes/cornell.gltf`, self-contained), rendered when no scene is given.
pub const DEFAULT_SCENE: &[u8] = include_bytes!("../scenes/cornell.gltf");
/// The name the default scene goes by in messages and default output names.
pub const DEFAULT_SCENE_NAME: &str = "cornell.gltf";
