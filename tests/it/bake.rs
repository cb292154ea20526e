//! The baked glTF (`hemirad::bake`): valid for the Khronos glTF-Validator, what it shows is the
//! camera render's picture by a path that does not share the renderer's rasteriser, and what the
//! input carried (names, cameras, lights, textures) carries over.

use glam::{DVec3, Vec3A};
use hemirad::bake::Bake;
use hemirad::cancel::CancelToken;
use hemirad::metrics::{relative_l2, unlit_pixels};
use hemirad::output::{decode_exr, exposure_scale, Exposure, Format, Frame, View};
use hemirad::pipeline::{self, Prepared, Solved};
use hemirad::render::{sample_offsets, LinearImage};
use hemirad::report::ReportInput;
use hemirad::scene::{load_slice, ImportLimits, NoExternal};
use hemirad::settings::{Caps, Settings};
use hemirad::solver::Quiet;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

fn solved(gltf: &[u8], settings: Settings) -> (Prepared, Solved) {
    let scene = load_slice(gltf, &NoExternal, "scene.gltf", &ImportLimits::default()).unwrap();
    let prepared = pipeline::prepare(scene, &settings, &Caps::default(), 0.0, &CancelToken::new()).unwrap();
    let solved = pipeline::solve(&prepared, &CancelToken::new(), &mut Quiet);
    (prepared, solved)
}

fn frame<'a>(prepared: &'a Prepared, solved: &'a Solved) -> Frame<'a> {
    let s = &solved.solution;
    let state = ReportInput {
        prepared,
        model: &solved.model,
        radiosity: &s.radiosity,
        progress: s.progress,
        stop: s.stop,
        energy: s.energy,
        ambient: s.ambient,
        max_row_sum: solved.max_row_sum,
        timings: prepared.timings,
    };
    let view = View { width: prepared.width, height: prepared.height, display: prepared.settings.display() };
    Frame::new(state, true, &solved.display, view)
}

/// A baked file's triangles in world space with the radiance at their corners, as the file's
/// documented reading gives it: `radiance_scale × (baseColorFactor × COLOR_0 + emissive)`
/// (untextured materials only), and the camera its extras name.
struct Baked {
    tris: Vec<[DVec3; 3]>,
    radiance: Vec<[DVec3; 3]>,
    eye: DVec3,
    forward: DVec3,
    up: DVec3,
    yfov: f64,
    extras: serde_json::Value,
}

fn read_baked(glb: &[u8]) -> Baked {
    let gltf = gltf::Gltf::from_slice(glb).expect("the gltf crate reads and validates the bake");
    let blob = gltf.blob.as_deref().expect("a binary chunk");
    let extras: serde_json::Value =
        serde_json::from_str(gltf.document.as_json().asset.extras.as_ref().expect("asset extras").get()).unwrap();
    let scale = extras["hemirad"]["radiance_scale"].as_f64().unwrap();
    let (mut tris, mut radiance) = (Vec::new(), Vec::new());
    let mut camera = None;
    let mut stack: Vec<(gltf::Node, glam::DMat4)> =
        gltf.document.default_scene().unwrap().nodes().map(|n| (n, glam::DMat4::IDENTITY)).collect();
    while let Some((node, parent)) = stack.pop() {
        let world = parent * glam::Mat4::from_cols_array_2d(&node.transform().matrix()).as_dmat4();
        stack.extend(node.children().map(|c| (c, world)));
        if let Some(c) = node.camera() {
            if c.index() == extras["hemirad"]["camera"].as_u64().unwrap() as usize {
                camera = Some((c, world));
            }
        }
        let Some(mesh) = node.mesh() else { continue };
        for prim in mesh.primitives() {
            let m = prim.material();
            let base =
                glam::DVec4::from_array(m.pbr_metallic_roughness().base_color_factor().map(f64::from)).truncate();
            assert!(m.pbr_metallic_roughness().base_color_texture().is_none(), "untextured scenes only");
            let emissive = glam::Vec3::from_array(m.emissive_factor()).as_dvec3()
                * f64::from(m.emissive_strength().unwrap_or(1.0));
            let reader = prim.reader(|_| Some(blob));
            let positions: Vec<DVec3> = reader
                .read_positions()
                .unwrap()
                .map(|p| world.transform_point3(glam::Vec3::from(p).as_dvec3()))
                .collect();
            let colors: Vec<DVec3> = match reader.read_colors(0).unwrap() {
                gltf::mesh::util::ReadColors::RgbF32(c) => c.map(|c| glam::Vec3::from(c).as_dvec3()).collect(),
                _ => panic!("COLOR_0 is float RGB"),
            };
            let indices: Vec<u32> = reader.read_indices().unwrap().into_u32().collect();
            for t in indices.chunks_exact(3) {
                let c = [0, 1, 2].map(|k| t[k] as usize);
                tris.push(c.map(|i| positions[i]));
                radiance.push(c.map(|i| (base * colors[i] + emissive) * scale));
            }
        }
    }
    let (camera, world) = camera.expect("the camera the extras name");
    let gltf::camera::Projection::Perspective(p) = camera.projection() else { panic!("a perspective camera") };
    Baked {
        tris,
        radiance,
        eye: world.transform_point3(DVec3::ZERO),
        forward: world.transform_vector3(DVec3::NEG_Z).normalize(),
        up: world.transform_vector3(DVec3::Y).normalize(),
        yfov: f64::from(p.yfov()),
        extras,
    }
}

/// Renders the baked triangles by ray casting: per pixel the camera render's sample positions,
/// each the nearest front-facing triangle's radiance interpolated by barycentrics (linear in
/// world space, which is what perspective-correct interpolation on the screen amounts to), the
/// background black; the pixel is the mean of its samples.
fn ray_cast(b: &Baked, width: usize, height: usize, supersample: usize) -> LinearImage {
    use obvhs::bvh2::builder::build_bvh2_from_tris;
    use obvhs::ray::{Ray, RayHit};
    use obvhs::triangle::Triangle;
    let origin = b.eye;
    let local = |p: DVec3| Vec3A::from((p - origin).as_vec3());
    let boxes: Vec<Triangle> =
        b.tris.iter().map(|t| Triangle { v0: local(t[0]), v1: local(t[1]), v2: local(t[2]) }).collect();
    let bvh = build_bvh2_from_tris(&boxes, obvhs::BvhBuildParams::medium_build(), &mut Default::default());
    // Möller–Trumbore in f64, edges inclusive, back faces culled: (t, barycentrics of v1 and v2).
    let hit = |t: &[DVec3; 3], d: DVec3| -> Option<(f64, f64, f64)> {
        let (e1, e2) = (t[1] - t[0], t[2] - t[0]);
        if e1.cross(e2).dot(d) >= 0.0 {
            return None;
        }
        let p = d.cross(e2);
        let det = e1.dot(p);
        let s = origin - t[0];
        let u = s.dot(p) / det;
        let q = s.cross(e1);
        let v = d.dot(q) / det;
        let dist = e2.dot(q) / det;
        const EDGE: f64 = 1e-9;
        (u >= -EDGE && v >= -EDGE && u + v <= 1.0 + EDGE && dist > 0.0).then_some((dist, u, v))
    };
    let right = b.forward.cross(b.up).normalize();
    let up = right.cross(b.forward);
    let tan = (b.yfov * 0.5).tan();
    let aspect = width as f64 / height as f64;
    let offsets = sample_offsets(supersample);
    let pixels: Vec<[f32; 4]> = (0..width * height)
        .into_par_iter()
        .map(|i| {
            let (x, y) = (i % width, i / width);
            let mut sum = [0.0f64; 4];
            for &(ox, oy) in &offsets {
                let nx = 2.0 * (x as f64 + f64::from(ox)) / width as f64 - 1.0;
                let ny = 1.0 - 2.0 * (y as f64 + f64::from(oy)) / height as f64;
                let d = (b.forward + right * (nx * tan * aspect) + up * (ny * tan)).normalize();
                let ray = Ray::new(Vec3A::ZERO, Vec3A::from(d.as_vec3()), 0.0, f32::INFINITY);
                let mut best = RayHit::none();
                let mut found: Option<(f64, f64, f64, usize)> = None;
                bvh.ray_traverse(ray, &mut best, |_, id| {
                    let tri = bvh.primitive_indices[id] as usize;
                    match hit(&b.tris[tri], d) {
                        Some((t, u, v)) if t < found.map_or(f64::INFINITY, |(ft, ..)| ft) => {
                            found = Some((t, u, v, tri));
                            t as f32
                        }
                        _ => f32::INFINITY,
                    }
                });
                if let Some((_, u, v, tri)) = found {
                    let c = b.radiance[tri];
                    let l = c[0] * (1.0 - u - v) + c[1] * u + c[2] * v;
                    sum[0] += l.x;
                    sum[1] += l.y;
                    sum[2] += l.z;
                    sum[3] += 1.0;
                }
            }
            sum.map(|s| (s / offsets.len() as f64) as f32)
        })
        .collect();
    LinearImage { width, height, pixels }
}

fn reference(name: &str) -> LinearImage {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/pathtrace/reference").join(name);
    decode_exr(&std::fs::read(p).unwrap()).unwrap()
}

/// Both bake modes of the Cornell box, ray-cast from the scene camera, against the camera render
/// of the same solution: relative L2 off the light within 0.5 %. The extras carry the PNG's
/// exposure, and the colours stay within glTF's 0..=1.
#[test]
fn the_baked_cornell_box_shows_the_camera_render() {
    let settings = Settings { width: Some(256), height: Some(256), ..Settings::default() };
    let (mut prepared, solved) = solved(hemirad::DEFAULT_SCENE, settings);
    let image = prepared.render(&solved.model, &solved.display, None);
    let unlit = unlit_pixels(&reference("cornell_256_mask.exr"));
    for mode in [Bake::Radiance, Bake::Irradiance] {
        prepared.settings.bake = Some(mode);
        let glb = Format::GLB.encode(&frame(&prepared, &solved)).unwrap();
        let baked = read_baked(&glb);
        let extras = &baked.extras["hemirad"];
        assert_eq!(extras["exposure"].as_f64(), Some(exposure_scale(&image, Exposure::Auto)));
        assert_eq!(extras["tonemap"], "aces");
        let cast = ray_cast(&baked, 256, 256, prepared.settings.supersample);
        let off_light = relative_l2(&cast, &image, Some(&unlit)).unwrap();
        let all = relative_l2(&cast, &image, None).unwrap();
        println!(
            "{mode:?} bake ray-cast against the camera render: {:.4} % off the light, {:.4} % over all pixels",
            off_light * 100.0,
            all * 100.0
        );
        assert!(off_light <= 0.005, "{mode:?}: {off_light}");
    }
}

/// A small scene with everything a bake carries over: a textured floor (its texture under a
/// `KHR_texture_transform`, mirrored and clamped), a double-sided wall, a lamp, a point and a spot
/// light, a perspective and an orthographic camera; and the PNG it embeds.
fn feature_scene() -> (String, Vec<u8>) {
    use base64::Engine as _;
    let mut png = Vec::new();
    let checker = image::RgbaImage::from_fn(4, 4, |x, y| {
        if (x + y) % 2 == 0 {
            image::Rgba([230, 200, 40, 255])
        } else {
            image::Rgba([30, 90, 200, 255])
        }
    });
    checker.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
    let mut blob: Vec<u8> = Vec::new();
    let mut views = Vec::new();
    let mut accessors = Vec::new();
    let mut add = |blob: &mut Vec<u8>, data: &[f32], kind: &str, count: usize, bounds: bool| {
        let start = blob.len();
        data.iter().for_each(|x| blob.extend_from_slice(&x.to_le_bytes()));
        views.push(serde_json::json!({"buffer": 0, "byteOffset": start, "byteLength": blob.len() - start}));
        let mut a =
            serde_json::json!({"bufferView": views.len() - 1, "componentType": 5126, "count": count, "type": kind});
        if bounds {
            let n = data.len() / count;
            let lo: Vec<f32> =
                (0..n).map(|i| data.iter().skip(i).step_by(n).copied().fold(f32::INFINITY, f32::min)).collect();
            let hi: Vec<f32> =
                (0..n).map(|i| data.iter().skip(i).step_by(n).copied().fold(f32::NEG_INFINITY, f32::max)).collect();
            a["min"] = serde_json::json!(lo);
            a["max"] = serde_json::json!(hi);
        }
        accessors.push(a);
        accessors.len() - 1
    };
    // Quads as two triangles each (no indices): floor facing +y, wall in x = 0.5 facing +x, lamp
    // facing −y under y = 1.
    let floor = [0., 0., 0., 0., 0., 1., 1., 0., 1., 0., 0., 0., 1., 0., 1., 1., 0., 0.];
    let floor_uv = [0., 0., 0., 1., 1., 1., 0., 0., 1., 1., 1., 0.];
    let wall = [0.5, 0., 0.2, 0.5, 0., 0.8, 0.5, 0.6, 0.8, 0.5, 0., 0.2, 0.5, 0.6, 0.8, 0.5, 0.6, 0.2];
    let lamp = [0.3, 0.99, 0.3, 0.7, 0.99, 0.3, 0.7, 0.99, 0.7, 0.3, 0.99, 0.3, 0.7, 0.99, 0.7, 0.3, 0.99, 0.7];
    let fp = add(&mut blob, &floor, "VEC3", 6, true);
    let fuv = add(&mut blob, &floor_uv, "VEC2", 6, false);
    let wp = add(&mut blob, &wall, "VEC3", 6, true);
    let lp = add(&mut blob, &lamp, "VEC3", 6, true);
    let image_start = blob.len();
    blob.extend_from_slice(&png);
    views.push(serde_json::json!({"buffer": 0, "byteOffset": image_start, "byteLength": png.len()}));
    let image_view = views.len() - 1;
    let b64 = base64::engine::general_purpose::STANDARD.encode(&blob);
    // A quarter turn about x: the spot and the orthographic camera look down −y.
    let h = std::f32::consts::FRAC_1_SQRT_2;
    let doc = serde_json::json!({
        "asset": {"version": "2.0"},
        "extensionsUsed": ["KHR_materials_emissive_strength", "KHR_texture_transform", "KHR_lights_punctual"],
        "scene": 0,
        "scenes": [{"nodes": [0, 1, 2, 3, 4, 5, 6]}],
        "nodes": [
            {"name": "floor_node", "mesh": 0},
            {"name": "wall_node", "mesh": 1},
            {"name": "lamp_node", "mesh": 2},
            {"name": "bulb", "translation": [0.2, 0.5, 0.5], "extensions": {"KHR_lights_punctual": {"light": 0}}},
            {"name": "spot", "translation": [0.8, 0.9, 0.5], "rotation": [-h, 0.0, 0.0, h],
             "extensions": {"KHR_lights_punctual": {"light": 1}}},
            {"name": "cam_p", "camera": 0, "translation": [0.5, 0.5, 2.5]},
            {"name": "cam_o", "camera": 1, "translation": [0.5, 3.0, 0.5], "rotation": [-h, 0.0, 0.0, h]},
        ],
        "meshes": [
            {"name": "floor_mesh", "primitives": [{"attributes": {"POSITION": fp, "TEXCOORD_0": fuv}, "material": 0}]},
            {"name": "wall_mesh", "primitives": [{"attributes": {"POSITION": wp}, "material": 1}]},
            {"name": "lamp_mesh", "primitives": [{"attributes": {"POSITION": lp}, "material": 2}]},
        ],
        "materials": [
            {"name": "floor", "pbrMetallicRoughness": {"baseColorFactor": [0.9, 0.8, 0.7, 1.0],
                "baseColorTexture": {"index": 0, "extensions": {"KHR_texture_transform":
                    {"offset": [0.1, 0.2], "rotation": 0.3, "scale": [2.0, 0.5]}}}}},
            {"name": "wall", "doubleSided": true, "pbrMetallicRoughness": {"baseColorFactor": [0.2, 0.6, 0.3, 1.0]}},
            {"name": "lamp", "emissiveFactor": [1.0, 0.9, 0.8],
             "extensions": {"KHR_materials_emissive_strength": {"emissiveStrength": 5.0}}},
        ],
        "textures": [{"source": 0, "sampler": 0}],
        "samplers": [{"wrapS": 33648, "wrapT": 33071}],
        "images": [{"bufferView": image_view, "mimeType": "image/png"}],
        "extensions": {"KHR_lights_punctual": {"lights": [
            {"type": "point", "color": [1.0, 0.5, 0.25], "intensity": 0.3},
            {"type": "spot", "intensity": 0.8, "spot": {"innerConeAngle": 0.2, "outerConeAngle": 0.6}},
        ]}},
        "cameras": [
            {"name": "persp", "type": "perspective", "perspective": {"yfov": 0.9, "znear": 0.05}},
            {"name": "ortho", "type": "orthographic", "orthographic": {"xmag": 0.7, "ymag": 0.7, "znear": 0.1, "zfar": 5.0}},
        ],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": blob.len(), "uri": format!("data:application/octet-stream;base64,{b64}")}],
    });
    (doc.to_string(), png)
}

/// What the input carried comes out: node, mesh and material names, both cameras, both lights
/// (the spot still pointing down), the texture's bytes and transform; the textured floor bakes as
/// irradiance and the wall as radiance by default, the wall's two sides as two single-sided
/// triangle sets; every colour lies in 0..=1 and the brightest is 1; hemirad reads its own bake.
#[test]
fn a_bake_carries_names_cameras_lights_and_textures_over() {
    let (doc, png) = feature_scene();
    let settings = Settings { width: Some(64), height: Some(64), elements: Some(600), ..Settings::default() };
    let (prepared, solved) = solved(doc.as_bytes(), settings);
    let glb = Format::GLB.encode(&frame(&prepared, &solved)).unwrap();
    let gltf = gltf::Gltf::from_slice(&glb).unwrap();
    let d = &gltf.document;
    let blob = gltf.blob.as_deref().unwrap();
    let names = |it: Vec<Option<&str>>| it.into_iter().map(|n| n.unwrap_or("-").to_owned()).collect::<Vec<_>>();
    let nodes = names(d.nodes().map(|n| n.name()).collect());
    for n in ["floor_node", "wall_node", "lamp_node", "cam_p", "cam_o", "bulb", "spot"] {
        assert!(nodes.iter().any(|x| x == n), "node {n} in {nodes:?}");
    }
    assert_eq!(names(d.meshes().map(|m| m.name()).collect()), ["floor_mesh", "wall_mesh", "lamp_mesh"]);
    let materials: Vec<gltf::Material> = d.materials().collect();
    assert_eq!(names(materials.iter().map(|m| m.name()).collect()), ["floor", "wall", "lamp"]);
    let json = d.as_json();
    let mode = |m: usize| {
        let extras: serde_json::Value = serde_json::from_str(json.materials[m].extras.as_ref().unwrap().get()).unwrap();
        extras["hemirad"]["bake"].as_str().unwrap().to_owned()
    };
    assert_eq!((mode(0), mode(1), mode(2)), ("irradiance".into(), "radiance".into(), "radiance".into()));
    assert!(materials.iter().all(|m| !m.double_sided()));
    assert_eq!(materials[1].pbr_metallic_roughness().base_color_factor(), [1.0; 4], "radiance: white");
    assert!(materials[2].emissive_strength().is_some_and(|s| s > 1.0), "the lamp's light is in its material");

    // The floor keeps its texture: the same bytes, sampler and transform.
    let info = materials[0].pbr_metallic_roughness().base_color_texture().expect("the floor's texture");
    let gltf::image::Source::View { view, mime_type } = info.texture().source().source() else { panic!() };
    assert_eq!((&blob[view.offset()..view.offset() + view.length()], mime_type), (&png[..], "image/png"));
    let sampler = info.texture().sampler();
    assert_eq!(
        (sampler.wrap_s(), sampler.wrap_t()),
        (gltf::texture::WrappingMode::MirroredRepeat, gltf::texture::WrappingMode::ClampToEdge)
    );
    let t = info.texture_transform().expect("the transform");
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
    assert!(close(&t.offset(), &[0.1, 0.2]) && close(&[t.rotation()], &[0.3]) && close(&t.scale(), &[2.0, 0.5]));
    assert_eq!(materials[0].pbr_metallic_roughness().base_color_factor(), [0.9, 0.8, 0.7, 1.0]);

    // Cameras and lights.
    let cameras: Vec<_> = d.cameras().map(|c| c.name().map(str::to_owned)).collect();
    assert_eq!(cameras, [Some("persp".to_owned()), Some("ortho".to_owned())]);
    let lights: Vec<_> = d.lights().unwrap().map(|l| l.kind()).collect();
    assert!(matches!(
        lights[..],
        [gltf::khr_lights_punctual::Kind::Point, gltf::khr_lights_punctual::Kind::Spot { .. }]
    ));
    let spot = d.nodes().find(|n| n.name() == Some("spot")).unwrap();
    let (_, rotation, _) = spot.transform().decomposed();
    let axis = glam::Quat::from_array(rotation) * glam::Vec3::NEG_Z;
    assert!((axis - glam::Vec3::NEG_Y).length() < 1e-5, "{axis}");

    // The wall's primitive holds both of its sides; colours in range, the brightest at 1.
    let model = &solved.model.mesh;
    let wall_faces = model.faces.iter().filter(|f| model.surfaces[f.surface as usize].material == 1).count();
    let mut peak = 0.0f32;
    for mesh in d.meshes() {
        for prim in mesh.primitives() {
            let r = prim.reader(|_| Some(blob));
            if mesh.name() == Some("wall_mesh") {
                assert_eq!(r.read_indices().unwrap().into_u32().count(), 2 * 3 * wall_faces);
            }
            let gltf::mesh::util::ReadColors::RgbF32(colors) = r.read_colors(0).unwrap() else { panic!() };
            for c in colors {
                assert!(c.iter().all(|x| (0.0..=1.0).contains(x)), "{c:?}");
                peak = peak.max(c[0].max(c[1]).max(c[2]));
            }
        }
    }
    assert_eq!(peak, 1.0);

    let again = load_slice(&glb, &NoExternal, "baked.glb", &ImportLimits::default()).unwrap();
    assert_eq!((again.cameras.len(), again.lights.points.len()), (2, 2));
    assert_eq!(again.stats.triangles, model.elements.len());
}

/// The pinned Khronos glTF-Validator (`tests/gltf-validator`), run with node on `files`: its
/// report, and whether every file had no error and no warning. Missing node or a missing install
/// fails the test (CI installs it: `.ci/run`).
fn khronos_validator(files: &[PathBuf]) -> (String, bool) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/gltf-validator");
    assert!(
        dir.join("node_modules/gltf-validator").is_dir(),
        "the glTF-Validator is not installed: run `npm ci --prefix tests/gltf-validator` (node and npm are required)"
    );
    let out = std::process::Command::new("node")
        .arg(dir.join("validate.js"))
        .args(files)
        .output()
        .unwrap_or_else(|e| panic!("cannot run node, which the glTF-Validator needs: {e}"));
    let report = String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(matches!(out.status.code(), Some(0 | 1)), "the validator did not run: {report}");
    (report, out.status.success())
}

/// Bakes of the Cornell box (`.glb`, and `.gltf` with its `.bin`), of the feature scene and of
/// every vendored sample scene that renders have no error and no warning in the Khronos
/// glTF-Validator.
#[test]
fn bakes_pass_the_khronos_validator() {
    let dir = tempfile::tempdir().unwrap();
    let quick = Settings {
        width: Some(64),
        height: Some(64),
        elements: Some(3000),
        max_shots: Some(300),
        ..Settings::default()
    };
    let mut files = Vec::new();
    let mut bake = |name: &str, prepared: &Prepared, solved: &Solved| {
        let path = dir.path().join(format!("{name}.glb"));
        std::fs::write(&path, Format::GLB.encode(&frame(prepared, solved)).unwrap()).unwrap();
        files.push(path);
    };
    let (prepared, cornell) = solved(hemirad::DEFAULT_SCENE, quick.clone());
    bake("cornell", &prepared, &cornell);
    let (json, bin) = hemirad::bake::bake(&frame(&prepared, &cornell)).unwrap().gltf("cornell split.bin").unwrap();
    std::fs::write(dir.path().join("cornell split.gltf"), json).unwrap();
    std::fs::write(dir.path().join("cornell split.bin"), bin).unwrap();
    let (doc, _) = feature_scene();
    for mode in [None, Some(Bake::Radiance)] {
        let (prepared, s) = solved(doc.as_bytes(), Settings { bake: mode, ..quick.clone() });
        bake(&format!("features-{mode:?}"), &prepared, &s);
    }
    let vendored = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scenes");
    let mut samples: Vec<PathBuf> = walk(&vendored);
    samples.sort();
    for path in &samples {
        let Ok(scene) = hemirad::scene::load_file(path, &ImportLimits::default()) else { continue };
        let Ok(prepared) = pipeline::prepare(scene, &quick, &Caps::default(), 0.0, &CancelToken::new()) else {
            continue;
        };
        let s = pipeline::solve(&prepared, &CancelToken::new(), &mut Quiet);
        let name = path.strip_prefix(&vendored).unwrap().to_string_lossy().replace(['/', ' '], "_");
        bake(&format!("sample-{name}"), &prepared, &s);
    }
    files.push(dir.path().join("cornell split.gltf"));
    let (report, clean) = khronos_validator(&files);
    println!("{report}");
    assert!(clean, "{report}");
    // Every file was validated, not just named.
    assert_eq!(report.matches(": 0 errors, 0 warnings").count(), files.len(), "{report}");
}

/// `.gltf` and `.glb` files under `dir`, recursively (none when it does not exist).
fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if matches!(p.extension().and_then(|x| x.to_str()), Some("gltf" | "glb")) {
                out.push(p);
            }
        }
    }
    out
}
