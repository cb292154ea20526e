//! Scene builders shared by the integration tests.

use base64::Engine as _;
use glam::{DVec3, Vec3};
use hemirad::cancel::CancelToken;
use hemirad::color::{Radiance, Radiosity, Rgb};
use hemirad::mesh::{Mesh, MeshSettings};
use hemirad::model::Model;
use hemirad::scene::{Material, Scene};
use hemirad::solver::{Quiet, Solver, SolverSettings, StopReason};

/// The real-world scenes the tests read, kept in the repository (`tests/scenes/`, each folder with
/// its source and licence), so no test depends on anything outside it.
pub fn scenes_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scenes")
}

pub fn material(rho: f64, emission: f64) -> Material {
    Material {
        source: None,
        reflectance: Rgb::splat(rho),
        emission: Radiance(Rgb::splat(emission)),
        double_sided: false,
        textures: Default::default(),
    }
}

/// A planar quad `origin + s·u + t·v`, s, t ∈ [0, 1]; front face along u × v.
pub fn quad(origin: DVec3, u: DVec3, v: DVec3) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let p = [origin, origin + u, origin + u + v, origin + v].map(|q| q.as_vec3()).to_vec();
    (p, vec![[0, 1, 2], [0, 2, 3]])
}

pub fn add_quad(scene: &mut Scene, name: &str, mat: usize, origin: DVec3, u: DVec3, v: DVec3) {
    let (p, t) = quad(origin, u, v);
    scene.add_surface(name, mat, p, t).unwrap();
}

/// An axis-aligned box `[0, size]` seen from inside (all six faces facing in), each face its own
/// surface; `materials[k]` for face k in the order −x, +x, −y, +y, −z, +z.
pub fn inward_box(scene: &mut Scene, size: DVec3, materials: [usize; 6]) {
    let (x, y, z) = (DVec3::X * size.x, DVec3::Y * size.y, DVec3::Z * size.z);
    let o = DVec3::ZERO;
    // (origin, u, v) with u × v pointing into the box.
    let faces = [
        (o, y, z),     // x = 0, normal +x
        (o + x, z, y), // x = X, normal −x
        (o, z, x),     // y = 0, normal +y
        (o + y, x, z), // y = Y, normal −y
        (o, x, y),     // z = 0, normal +z
        (o + z, y, x), // z = Z, normal −z
    ];
    for (k, (orig, u, v)) in faces.into_iter().enumerate() {
        add_quad(scene, &format!("face{k}"), materials[k], orig, u, v);
    }
}

/// An icosphere of radius `r` around the origin with `levels` subdivisions; triangles face inward.
pub fn inward_icosphere(levels: u32, r: f32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let (p, t) = hemirad::bench::icosphere(levels);
    (p.into_iter().map(|q| q * r).collect(), t)
}

/// How many `.gltf` and `.glb` files `tests/scenes` holds (its README lists them).
pub const SCENE_FILES: usize = 32;

/// Every `.gltf` and `.glb` under [`scenes_dir`], sorted.
pub fn scene_files() -> Vec<std::path::PathBuf> {
    let mut files = Vec::new();
    let mut stack = vec![scenes_dir()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if matches!(p.extension().and_then(|x| x.to_str()), Some("gltf" | "glb")) {
                files.push(p);
            }
        }
    }
    files.sort();
    files
}

/// Meshes and solves to `threshold` (or `max_shots`), returning the model and the solver state.
pub fn solve(
    scene: &Scene,
    elements: usize,
    settings: SolverSettings,
) -> (Model, Vec<Radiosity>, StopReason, hemirad::solver::Energy, u64) {
    let model = Model::of(scene, &MeshSettings::new(elements));
    let mut solver = Solver::new(&model, settings);
    let stop = solver.run(&CancelToken::new(), &mut Quiet);
    let b = solver.radiosity().to_vec();
    let e = solver.energy();
    let shots = solver.progress().shots;
    drop(solver);
    (model, b, stop, e, shots)
}

/// Area-weighted mean radiosity of one surface (front side).
pub fn surface_mean(mesh: &Mesh, b: &[Radiosity], surface: usize) -> Rgb {
    let mut sum = Rgb::ZERO;
    let mut area = 0.0;
    for (e, v) in mesh.elements.iter().zip(b) {
        if e.surface as usize == surface {
            sum += v.0 * e.area;
            area += e.area;
        }
    }
    sum / area
}

/// One object of a test glTF file.
pub struct Obj {
    pub name: &'static str,
    pub positions: Vec<[f32; 3]>,
    pub indices: Option<Vec<u32>>,
    pub base_color: [f32; 3],
    pub emission: [f32; 3],
    pub strength: Option<f32>,
    pub double_sided: bool,
}

impl Obj {
    pub fn new(name: &'static str, positions: Vec<[f32; 3]>, indices: Vec<u32>) -> Self {
        Obj {
            name,
            positions,
            indices: Some(indices),
            base_color: [0.5; 3],
            emission: [0.0; 3],
            strength: None,
            double_sided: false,
        }
    }
}

/// A self-contained glTF (data URI) with one node/mesh/material per object, and a camera at
/// `camera` looking down −z when given.
pub fn gltf_json(objects: &[Obj], camera: Option<[f32; 3]>) -> String {
    let mut blob = Vec::new();
    let (mut views, mut accessors, mut meshes, mut nodes, mut materials) = (vec![], vec![], vec![], vec![], vec![]);
    for (k, o) in objects.iter().enumerate() {
        let start = blob.len();
        for p in &o.positions {
            for c in p {
                blob.extend_from_slice(&c.to_le_bytes());
            }
        }
        views.push(serde_json::json!({"buffer": 0, "byteOffset": start, "byteLength": blob.len() - start}));
        let mut min = [f32::INFINITY; 3];
        let mut max = [f32::NEG_INFINITY; 3];
        for p in &o.positions {
            for i in 0..3 {
                min[i] = min[i].min(p[i]);
                max[i] = max[i].max(p[i]);
            }
        }
        accessors.push(serde_json::json!({"bufferView": views.len() - 1, "componentType": 5126, "count": o.positions.len(), "type": "VEC3", "min": min, "max": max}));
        let pos_acc = accessors.len() - 1;
        let mut prim = serde_json::json!({"attributes": {"POSITION": pos_acc}, "material": k});
        if let Some(idx) = &o.indices {
            let start = blob.len();
            for i in idx {
                blob.extend_from_slice(&i.to_le_bytes());
            }
            views.push(serde_json::json!({"buffer": 0, "byteOffset": start, "byteLength": blob.len() - start}));
            accessors.push(serde_json::json!({"bufferView": views.len() - 1, "componentType": 5125, "count": idx.len(), "type": "SCALAR"}));
            prim["indices"] = serde_json::json!(accessors.len() - 1);
        }
        meshes.push(serde_json::json!({"name": o.name, "primitives": [prim]}));
        nodes.push(serde_json::json!({"name": o.name, "mesh": k}));
        let mut m = serde_json::json!({"name": o.name, "doubleSided": o.double_sided,
            "pbrMetallicRoughness": {"baseColorFactor": [o.base_color[0], o.base_color[1], o.base_color[2], 1.0]},
            "emissiveFactor": o.emission});
        if let Some(s) = o.strength {
            m["extensions"] = serde_json::json!({"KHR_materials_emissive_strength": {"emissiveStrength": s}});
        }
        materials.push(m);
    }
    let mut cameras = vec![];
    if let Some(c) = camera {
        cameras.push(
            serde_json::json!({"type": "perspective", "perspective": {"yfov": 0.8, "znear": 0.01, "aspectRatio": 1.0}}),
        );
        nodes.push(serde_json::json!({"name": "camera", "camera": 0, "translation": c}));
    }
    let b64 = base64::engine::general_purpose::STANDARD.encode(&blob);
    let doc = serde_json::json!({
        "asset": {"version": "2.0"},
        "extensionsUsed": ["KHR_materials_emissive_strength"],
        "scene": 0,
        "scenes": [{"nodes": (0..nodes.len()).collect::<Vec<_>>()}],
        "nodes": nodes, "meshes": meshes, "materials": materials, "cameras": cameras,
        "accessors": accessors, "bufferViews": views,
        "buffers": [{"byteLength": blob.len(), "uri": format!("data:application/octet-stream;base64,{b64}")}],
    });
    if cameras_empty(&doc) {
        let mut d = doc;
        d.as_object_mut().unwrap().remove("cameras");
        return d.to_string();
    }
    doc.to_string()
}

fn cameras_empty(doc: &serde_json::Value) -> bool {
    doc["cameras"].as_array().is_some_and(|a| a.is_empty())
}

/// A unit quad in the z = 0 plane facing +z, as a test object.
pub fn quad_obj(name: &'static str, z: f32) -> Obj {
    Obj::new(name, vec![[0.0, 0.0, z], [1.0, 0.0, z], [1.0, 1.0, z], [0.0, 1.0, z]], vec![0, 1, 2, 0, 2, 3])
}
