//! Textures and punctual lights, against closed forms.

use crate::common::*;
use base64::Engine as _;
use hemirad::cancel::CancelToken;
use hemirad::mesh::MeshSettings;
use hemirad::model::Model;
use hemirad::scene::{load_slice, ImportLimits, NoExternal};
use hemirad::solver::{Quiet, Solver, SolverSettings};

/// A PNG data URI: the left half white, the right half black (sRGB).
fn half_white_png() -> String {
    let img =
        image::RgbaImage::from_fn(
            16,
            16,
            |x, _| if x < 8 { image::Rgba([255; 4]) } else { image::Rgba([0, 0, 0, 255]) },
        );
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
    format!("data:image/png;base64,{}", base64::engine::general_purpose::STANDARD.encode(png))
}

/// A unit quad with texture coordinates, its material using the image, lit from above.
fn textured_quad(transform: Option<serde_json::Value>) -> String {
    let json = gltf_json(&[quad_obj("floor", 0.0)], None);
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    // Append TEXCOORD_0 = (x, y) of each corner to the buffer.
    let uri = v["buffers"][0]["uri"].as_str().unwrap().to_owned();
    let mut blob = base64::engine::general_purpose::STANDARD.decode(uri.split(',').nth(1).unwrap()).unwrap();
    let start = blob.len();
    for (u, w) in [(0.0f32, 0.0f32), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)] {
        blob.extend_from_slice(&u.to_le_bytes());
        blob.extend_from_slice(&w.to_le_bytes());
    }
    v["buffers"][0]["byteLength"] = serde_json::json!(blob.len());
    v["buffers"][0]["uri"] = serde_json::json!(format!(
        "data:application/octet-stream;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(&blob)
    ));
    v["bufferViews"]
        .as_array_mut()
        .unwrap()
        .push(serde_json::json!({"buffer": 0, "byteOffset": start, "byteLength": 32}));
    let view = v["bufferViews"].as_array().unwrap().len() - 1;
    v["accessors"]
        .as_array_mut()
        .unwrap()
        .push(serde_json::json!({"bufferView": view, "componentType": 5126, "count": 4, "type": "VEC2"}));
    let acc = v["accessors"].as_array().unwrap().len() - 1;
    v["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"] = serde_json::json!(acc);
    v["images"] = serde_json::json!([{"uri": half_white_png()}]);
    v["samplers"] = serde_json::json!([{"wrapS": 33071, "wrapT": 33071}]);
    v["textures"] = serde_json::json!([{"source": 0, "sampler": 0}]);
    let mut info = serde_json::json!({"index": 0});
    if let Some(t) = transform {
        info["extensions"] = serde_json::json!({"KHR_texture_transform": t});
        v["extensionsUsed"].as_array_mut().unwrap().push(serde_json::json!("KHR_texture_transform"));
    }
    v["materials"][0]["pbrMetallicRoughness"]["baseColorFactor"] = serde_json::json!([0.8, 0.8, 0.8, 1.0]);
    v["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"] = info;
    v.to_string()
}

#[test]
fn base_color_textures_set_element_reflectance_in_linear_space() {
    let scene = load_slice(textured_quad(None).as_bytes(), &NoExternal, "t.gltf", &ImportLimits::default()).unwrap();
    assert_eq!(scene.textures.len(), 1);
    let model = Model::of(&scene, &MeshSettings::new(512));
    let mesh = &model.mesh;
    let area: f64 = mesh.elements.iter().map(|e| e.area).sum();
    let mean = mesh.elements.iter().map(|e| e.reflectance.r * e.area).sum::<f64>() / area;
    // Half white (linear 1), half black, times the factor 0.8.
    assert!((mean - 0.4).abs() < 0.01, "{mean}");
    for e in &mesh.elements {
        let expect = if e.centroid.x < 0.45 {
            0.8
        } else if e.centroid.x > 0.55 {
            0.0
        } else {
            continue;
        };
        assert!((e.reflectance.r - expect).abs() < 0.05, "{:?}: {}", e.centroid, e.reflectance.r);
    }
    // KHR_texture_transform with offset 0.5 in u and clamped wrapping: everything reads black.
    let moved = textured_quad(Some(serde_json::json!({"offset": [0.5, 0.0]})));
    let scene = load_slice(moved.as_bytes(), &NoExternal, "t.gltf", &ImportLimits::default()).unwrap();
    let model = Model::of(&scene, &MeshSettings::new(512));
    let mesh = &model.mesh;
    let right = mesh.elements.iter().filter(|e| e.centroid.x > 0.1).map(|e| e.reflectance.r).fold(0.0, f64::max);
    assert!(right < 0.05, "{right}");
}

fn lit_floor(light: serde_json::Value) -> hemirad::scene::Scene {
    // A 4 m floor, a light node 1 m above its centre.
    let floor = Obj::new(
        "floor",
        vec![[-2.0, 0.0, -2.0], [2.0, 0.0, -2.0], [2.0, 0.0, 2.0], [-2.0, 0.0, 2.0]],
        vec![0, 2, 1, 0, 3, 2],
    );
    let mut v: serde_json::Value = serde_json::from_str(&gltf_json(&[floor], None)).unwrap();
    v["extensionsUsed"].as_array_mut().unwrap().push(serde_json::json!("KHR_lights_punctual"));
    v["extensions"] = serde_json::json!({"KHR_lights_punctual": {"lights": [light]}});
    // Spot lights shine down their node's −z: turn the node so −z points down.
    v["nodes"].as_array_mut().unwrap().push(serde_json::json!({
        "translation": [0.0, 1.0, 0.0],
        "rotation": [-std::f64::consts::FRAC_1_SQRT_2, 0.0, 0.0, std::f64::consts::FRAC_1_SQRT_2],
        "extensions": {"KHR_lights_punctual": {"light": 0}}
    }));
    v["scenes"][0]["nodes"] = serde_json::json!([0, 1]);
    load_slice(v.to_string().as_bytes(), &NoExternal, "light.gltf", &ImportLimits::default()).unwrap()
}

#[test]
fn point_light_irradiance_follows_the_inverse_square_law() {
    let scene = lit_floor(serde_json::json!({"type": "point", "intensity": 10.0, "color": [1.0, 0.5, 0.25]}));
    assert_eq!(scene.lights.points.len(), 1);
    let model = Model::of(&scene, &MeshSettings::new(4000));
    let mesh = &model.mesh;
    let mut solver =
        Solver::new(&model, SolverSettings { hemicube: 256, threshold: 1e-6, ..SolverSettings::default() });
    solver.run(&CancelToken::new(), &mut Quiet);
    let b = solver.radiosity();
    // Floor ρ = 0.5 (the test helper's default): B = ρ I cos θ / r² = ρ I h / r³, h = 1.
    let (mut worst, mut num, mut den) = (0.0f64, 0.0, 0.0);
    for (e, v) in mesh.elements.iter().zip(b) {
        let r = e.centroid.distance(glam::DVec3::Y);
        let exact = 0.5 * 10.0 / (r * r * r);
        num += e.area * (v.r - exact).powi(2);
        den += e.area * exact * exact;
        // Far out the floor is seen at a grazing angle and an element covers about a pixel.
        if r < 1.5 {
            worst = worst.max((v.r / exact - 1.0).abs());
        }
        assert!((v.g / v.r - 0.5).abs() < 1e-9, "colour");
    }
    let rms = (num / den).sqrt();
    println!(
        "point light over a floor: element RMS error {:.2} %, worst within 1.5 m {:.2} %",
        rms * 100.0,
        worst * 100.0
    );
    // Measured: RMS 0.13 %, worst 0.25 %.
    assert!(rms < 0.0035, "{rms}");
    assert!(worst < 0.006, "{worst}");
    let e = solver.energy();
    assert!(((e.absorbed + e.escaped + e.unshot).r / e.emitted.r - 1.0).abs() < 1e-9);
    // A point light of intensity I sends 4π I; the floor below catches what its solid angle holds.
    assert!((e.emitted.r - 4.0 * std::f64::consts::PI * 10.0).abs() < 1e-6);
}

#[test]
fn spot_lights_light_only_their_cone() {
    let scene = lit_floor(
        serde_json::json!({"type": "spot", "intensity": 10.0, "spot": {"innerConeAngle": 0.3, "outerConeAngle": 0.5}}),
    );
    let model = Model::of(&scene, &MeshSettings::new(4000));
    let mesh = &model.mesh;
    let mut solver =
        Solver::new(&model, SolverSettings { hemicube: 256, threshold: 1e-6, ..SolverSettings::default() });
    solver.run(&CancelToken::new(), &mut Quiet);
    for (e, v) in mesh.elements.iter().zip(solver.radiosity()) {
        let angle = (e.centroid.x.hypot(e.centroid.z)).atan2(1.0);
        let r = e.centroid.distance(glam::DVec3::Y);
        if angle < 0.28 {
            let exact = 0.5 * 10.0 / (r * r * r);
            assert!((v.r / exact - 1.0).abs() < 0.08, "inside the cone at {angle}: {} vs {exact}", v.r);
        } else if angle > 0.55 {
            assert!(v.r < 1e-3, "outside the cone at {angle}: {}", v.r);
        }
    }
}
