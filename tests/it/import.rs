//! glTF import: the features real files use, and files that must be refused.

use crate::common::*;
use hemirad::scene::{self, load_file, load_slice, ImportLimits, NoExternal, Projection, Scene, SceneError};
use std::path::Path;

/// Imports a file of `tests/scenes` by its path there.
fn load(rel: &str) -> Result<Scene, SceneError> {
    load_file(&scenes_dir().join(rel), &ImportLimits::default())
}

#[test]
fn primitive_modes_strips_fans_and_skipped_lines() {
    let s = load("MeshPrimitiveModes/glTF/MeshPrimitiveModes.gltf").unwrap();
    // TRIANGLES, TRIANGLE_STRIP and TRIANGLE_FAN expand to 16 triangles; 4 point/line primitives.
    assert_eq!(s.stats.triangles, 16);
    assert_eq!(s.stats.skipped_primitives, 4);
    assert!(s.warnings.iter().any(|w| w.contains("point or line")), "{:?}", s.warnings);
}

#[test]
fn sparse_accessors_substitute_values() {
    for rel in [
        "SimpleSparseAccessor/glTF/SimpleSparseAccessor.gltf",
        "SimpleSparseAccessor/glTF-Embedded/SimpleSparseAccessor.gltf",
    ] {
        let s = load(rel).unwrap();
        assert_eq!(s.stats.triangles, 12);
        // The dense base is a 1 unit high strip; three sparse values lift vertices to y = 2, 3, 4.
        assert!((s.bounds().max.y - 4.0).abs() < 1e-6, "{:?}", s.bounds());
    }
}

/// Signed volume Σ p0 · (p1 × p2) / 6: positive when a closed mesh's triangles face outward.
fn signed_volume(s: &hemirad::scene::Surface) -> f64 {
    s.triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| s.positions[i as usize].as_dvec3());
            a.dot(b.cross(c)) / 6.0
        })
        .sum()
}

#[test]
fn mirroring_transforms_keep_triangles_facing_out() {
    let s = load("NegativeScaleTest/glTF/NegativeScaleTest.gltf").unwrap();
    // Meshes 5, 6, 7 are closed and each is instanced once with scale +1 and once with −1.
    for mesh in [5usize, 6, 7] {
        let vols: Vec<f64> = s
            .surfaces
            .iter()
            .filter(|x| x.source.mesh.as_ref().is_some_and(|m| m.index == mesh))
            .map(|x| {
                // Relative to the instance's own centre, so translation does not matter.
                let c = x.positions.iter().map(|p| p.as_dvec3()).sum::<glam::DVec3>() / x.positions.len() as f64;
                let mut y = x.clone();
                y.positions = x.positions.iter().map(|p| (p.as_dvec3() - c).as_vec3()).collect();
                signed_volume(&y)
            })
            .collect();
        assert!(vols.len() >= 2, "mesh {mesh}: {vols:?}");
        assert!(vols.iter().all(|&v| v > 0.0), "mesh {mesh} instances face inward: {vols:?}");
    }
}

#[test]
fn node_matrices_materials_cameras_and_scenes() {
    let b = load("Box/glTF-Binary/Box.glb").unwrap();
    assert_eq!(b.stats.triangles, 12);
    assert_eq!(b.materials.len(), 1);
    assert!((b.materials[0].reflectance.r - 0.8).abs() < 1e-6 && b.materials[0].reflectance.g == 0.0);
    // A −90° turn about x maps the box's y extent onto z: still a unit cube about the origin.
    let bb = b.bounds();
    assert!((bb.max - bb.min - glam::DVec3::ONE).abs().max_element() < 1e-5, "{bb:?}");

    let c = load("Cameras/glTF/Cameras.gltf").unwrap();
    assert_eq!(c.cameras.len(), 2);
    assert!(matches!(c.view(None).unwrap().projection, Projection::Perspective { .. }));
    assert!(c.cameras.iter().any(|k| matches!(k.projection, Projection::Orthographic { .. })));
    assert!(matches!(c.view(Some(7)), Err(SceneError::NoSuchCamera { index: 7, count: 2 })));

    let m = load("MultipleScenes/glTF/MultipleScenes.gltf").unwrap();
    assert_eq!(m.stats.triangles, 2, "the default scene (1) is the square");

    let t = load("TriangleWithoutIndices/glTF/TriangleWithoutIndices.gltf").unwrap();
    assert_eq!(t.stats.triangles, 1);

    let spaces = load("Box With Spaces/glTF/Box With Spaces.gltf").unwrap();
    assert_eq!(spaces.stats.triangles, 12);
}

#[test]
fn emissive_strength_scales_emission() {
    let s = load("EmissiveStrengthTest/glTF-Binary/EmissiveStrengthTest.glb").unwrap();
    let mut strengths: Vec<f64> = s.materials.iter().filter(|m| m.is_emitter()).map(|m| m.emission.0.g / 0.5).collect();
    strengths.sort_by(f64::total_cmp);
    let want = [1.0, 2.0, 4.0, 8.0, 16.0];
    assert_eq!(strengths.len(), 5);
    for (g, w) in strengths.iter().zip(want) {
        assert!((g - w).abs() < 1e-5, "{strengths:?}");
    }
    // A strength far above 1 on a double-sided emitter, as Blender writes a lamp panel.
    let lamp = Obj { emission: [1.0; 3], strength: Some(100.0), double_sided: true, ..quad_obj("lamp", 0.0) };
    let s =
        load_slice(gltf_json(&[lamp], None).as_bytes(), &NoExternal, "lamp.gltf", &ImportLimits::default()).unwrap();
    assert!((s.materials[0].emission.0.r - 100.0).abs() < 1e-9 && s.materials[0].double_sided);
}

#[test]
fn a_missing_buffer_file_is_named() {
    // A real .gltf whose .bin did not come along.
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(scenes_dir().join("Box/glTF/Box.gltf"), dir.path().join("Box.gltf")).unwrap();
    let e = load_file(&dir.path().join("Box.gltf"), &ImportLimits::default()).unwrap_err().to_string();
    assert!(e.contains("Box0.bin"), "{e}");
}

#[test]
fn every_real_scene_loads() {
    let files = scene_files();
    assert_eq!(files.len(), SCENE_FILES, "{files:?}");
    for f in files {
        let s = load_file(&f, &ImportLimits::default()).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        assert!(s.stats.triangles > 0 || !s.warnings.is_empty(), "{}", f.display());
    }
}

fn with_buffer_uri(uri: &str) -> String {
    let json = gltf_json(&[quad_obj("q", 0.0)], None);
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["buffers"][0]["uri"] = serde_json::json!(uri);
    v.to_string()
}

#[test]
fn uris_cannot_reach_outside_the_scene() {
    let dir = tempfile::tempdir().unwrap();
    let scene_dir = dir.path().join("scene");
    std::fs::create_dir(&scene_dir).unwrap();
    std::fs::write(dir.path().join("outside.bin"), vec![0u8; 4096]).unwrap();
    for uri in [
        "/etc/passwd",
        "../outside.bin",
        "file:///etc/passwd",
        "http://example.com/a.bin",
        "%FF.bin",
        "sub/../../outside.bin",
        "C:\\x.bin",
    ] {
        let path = scene_dir.join("s.gltf");
        std::fs::write(&path, with_buffer_uri(uri)).unwrap();
        let err = load_file(&path, &ImportLimits::default()).unwrap_err();
        assert!(matches!(err, SceneError::Uri { .. }), "{uri}: {err}");
        // Uploads never resolve anything external at all.
        let err = load_slice(with_buffer_uri(uri).as_bytes(), &NoExternal, "upload.gltf", &ImportLimits::default())
            .unwrap_err();
        assert!(matches!(err, SceneError::Uri { .. }), "{uri}: {err}");
    }
    // A relative file beside the scene is fine.
    let json = gltf_json(&[quad_obj("q", 0.0)], None);
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    let data = v["buffers"][0]["uri"].as_str().unwrap().split(',').nth(1).unwrap().to_owned();
    use base64::Engine as _;
    std::fs::write(scene_dir.join("q b.bin"), base64::engine::general_purpose::STANDARD.decode(data).unwrap()).unwrap();
    let path = scene_dir.join("ok.gltf");
    std::fs::write(&path, with_buffer_uri("q%20b.bin")).unwrap();
    assert_eq!(load_file(&path, &ImportLimits::default()).unwrap().stats.triangles, 2);
}

fn refuse(json: &str) -> String {
    let e = load_slice(json.as_bytes(), &NoExternal, "t.gltf", &ImportLimits::default()).unwrap_err();
    e.to_string()
}

fn edit(f: impl FnOnce(&mut serde_json::Value)) -> String {
    let mut v: serde_json::Value = serde_json::from_str(&gltf_json(&[quad_obj("q", 0.0)], None)).unwrap();
    f(&mut v);
    v.to_string()
}

#[test]
fn malformed_files_are_refused_with_reasons() {
    // Node cycle (passes the gltf crate's validation).
    let e = refuse(&edit(|v| {
        v["nodes"][0]["children"] = serde_json::json!([1]);
        v["nodes"].as_array_mut().unwrap().push(serde_json::json!({"children": [0]}));
    }));
    assert!(e.contains("reached twice"), "{e}");
    // Index past the vertex count.
    let e = refuse(&edit(|v| {
        let data = gltf_index_patch();
        v["buffers"][0]["uri"] = serde_json::json!(data);
    }));
    assert!(e.contains("index") || e.contains("accessor"), "{e}");
    // Accessor count running past its buffer view.
    let e = refuse(&edit(|v| v["accessors"][0]["count"] = serde_json::json!(1_000_000)));
    assert!(e.contains("accessor"), "{e}");
    // A required extension we cannot honour.
    let e = refuse(&edit(|v| {
        v["extensionsRequired"] = serde_json::json!(["KHR_draco_mesh_compression"]);
        v["extensionsUsed"] = serde_json::json!(["KHR_draco_mesh_compression"]);
    }));
    assert!(e.contains("KHR_draco_mesh_compression"), "{e}");
    // Buffer shorter than declared.
    let e = refuse(&edit(|v| v["buffers"][0]["byteLength"] = serde_json::json!(100_000)));
    assert!(e.contains("byteLength") || e.contains("truncated") || e.contains("Buffer"), "{e}");
    // Not glTF at all.
    for junk in ["", "{", "glTF\u{2}\0\0\0garbage", "null", "[]"] {
        let e = load_slice(junk.as_bytes(), &NoExternal, "junk", &ImportLimits::default()).unwrap_err();
        assert!(!e.to_string().is_empty());
    }
    // Limits are enforced from declared sizes.
    let tight = ImportLimits { max_triangles: 1, ..ImportLimits::default() };
    let e = load_slice(gltf_json(&[quad_obj("q", 0.0)], None).as_bytes(), &NoExternal, "t", &tight).unwrap_err();
    assert!(matches!(e, SceneError::TooLarge { .. }), "{e}");
}

/// The quad's buffer with one index pointing past the four vertices.
fn gltf_index_patch() -> String {
    use base64::Engine as _;
    let mut blob = Vec::new();
    for p in [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]] {
        for c in p {
            blob.extend_from_slice(&c.to_le_bytes());
        }
    }
    for i in [0u32, 1, 2, 0, 2, 99] {
        blob.extend_from_slice(&i.to_le_bytes());
    }
    format!("data:application/octet-stream;base64,{}", base64::engine::general_purpose::STANDARD.encode(blob))
}

#[test]
fn truncated_glb_is_refused() {
    let glb = std::fs::read(scenes_dir().join("Box/glTF-Binary/Box.glb")).unwrap();
    for cut in [glb.len() - 1, glb.len() / 2, 20, 12, 4] {
        let e = load_slice(&glb[..cut], &NoExternal, "Box.glb", &ImportLimits::default()).unwrap_err();
        assert!(matches!(e, SceneError::Parse { .. } | SceneError::Buffer { .. }), "cut {cut}: {e}");
    }
}

#[test]
fn the_shipped_cornell_box_is_the_published_one() {
    let s = load_slice(hemirad::DEFAULT_SCENE, &NoExternal, "cornell.gltf", &ImportLimits::default()).unwrap();
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    assert_eq!(s.stats.triangles, 32);
    let cam = s.view(None).unwrap();
    assert!((cam.eye - glam::Vec3::new(0.278, 0.273, -0.8)).length() < 1e-6);
    assert!((cam.forward - glam::Vec3::Z).length() < 1e-6, "{:?}", cam.forward);
    match cam.projection {
        Projection::Perspective { yfov, .. } => assert!((yfov.to_degrees() - 39.3077).abs() < 1e-3),
        p => panic!("{p:?}"),
    }
    let light = s.materials.iter().find(|m| m.is_emitter()).unwrap();
    assert!((light.emission.0.r - 18.387).abs() < 1e-4 && (light.emission.0.b - 6.75357).abs() < 1e-4);
    let _ = scene::MAX_REFLECTANCE;
    let _ = Path::new("");
}
