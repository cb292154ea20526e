//! Decompression bombs and caps: small files that declare huge things. Each must be refused (or,
//! for a texture, left out with a warning) from what it declares, quickly and without allocating
//! what it declares.
//!
//! Time and memory are measured in a child process (this test binary, re-run on the one test
//! [`measured_child`] with the bomb's file in [`CHILD_ENV`]), so other tests running in parallel do
//! not disturb the figures. The child reads the bomb, resets its peak resident set
//! (`/proc/self/clear_refs`), imports with the default [`ImportLimits`], and prints the time, the
//! growth of its peak resident set (VmHWM) and of its peak address space (VmPeak, which also sees
//! allocations that are never touched), and the importer's message. The parent checks that each
//! is refused in under a second, with a clear message, in less than [`MAX_GROWTH_KIB`] above the
//! baseline.

use crate::common::{gltf_json, quad_obj};
use base64::Engine as _;
use hemirad::scene::{load_slice, ImportLimits, NoExternal, SceneError};
use std::time::Instant;

const CHILD_ENV: &str = "HEMIRAD_BOMB_CHILD";
/// Most the resident set or the address space may grow while a bomb is refused.
const MAX_GROWTH_KIB: u64 = 100 * 1024;
/// Longest a refusal may take.
const MAX_SECONDS: f64 = 1.0;

/// A small valid scene (one quad, data: URI buffer) as JSON, edited by `f`.
fn edit(f: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let mut v: serde_json::Value = serde_json::from_str(&gltf_json(&[quad_obj("q", 0.0)], None)).unwrap();
    f(&mut v);
    v.to_string().into_bytes()
}

fn data_uri(bytes: &[u8]) -> String {
    format!("data:application/octet-stream;base64,{}", base64::engine::general_purpose::STANDARD.encode(bytes))
}

/// CRC-32 (ISO-HDLC, as PNG uses it).
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

fn png_chunk(out: &mut Vec<u8>, ty: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let start = out.len();
    out.extend_from_slice(ty);
    out.extend_from_slice(data);
    let crc = crc32(&out[start..]);
    out.extend_from_slice(&crc.to_be_bytes());
}

/// A PNG of a few dozen bytes whose header declares `w × h` RGBA8 pixels (its data is one empty
/// zlib stream: decoding it would fail, but only after allocating the image).
fn png_declaring(w: u32, h: u32) -> Vec<u8> {
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 6, 0, 0, 0]); // 8-bit RGBA, deflate, no filter, no interlace
    png_chunk(&mut png, b"IHDR", &ihdr);
    png_chunk(&mut png, b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]);
    png_chunk(&mut png, b"IEND", &[]);
    png
}

/// The quad with a base-colour texture from `png` (and texture coordinates for it).
fn textured(png: &[u8]) -> Vec<u8> {
    let uv: Vec<u8> = [0.0f32, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0].iter().flat_map(|c| c.to_le_bytes()).collect();
    edit(|v| {
        v["buffers"].as_array_mut().unwrap().push(serde_json::json!({"byteLength": uv.len(), "uri": data_uri(&uv)}));
        v["bufferViews"].as_array_mut().unwrap().push(serde_json::json!({"buffer": 1, "byteLength": uv.len()}));
        let view = v["bufferViews"].as_array().unwrap().len() - 1;
        v["accessors"]
            .as_array_mut()
            .unwrap()
            .push(serde_json::json!({"bufferView": view, "componentType": 5126, "count": 4, "type": "VEC2"}));
        let acc = v["accessors"].as_array().unwrap().len() - 1;
        v["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"] = serde_json::json!(acc);
        v["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"] = serde_json::json!({"index": 0});
        v["textures"] = serde_json::json!([{"source": 0}]);
        let b64 = base64::engine::general_purpose::STANDARD.encode(png);
        v["images"] = serde_json::json!([{"uri": format!("data:image/png;base64,{b64}")}]);
    })
}

/// `n` nodes, node `i` the only child of node `i − 1` (or of node `n − 1`, a cycle, when `cycle`).
fn node_chain(n: usize, cycle: bool) -> Vec<u8> {
    edit(|v| {
        let mut nodes: Vec<serde_json::Value> = (1..n).map(|i| serde_json::json!({"children": [i]})).collect();
        nodes.push(if cycle {
            serde_json::json!({"children": [0], "mesh": 0})
        } else {
            serde_json::json!({"mesh": 0})
        });
        v["nodes"] = serde_json::Value::Array(nodes);
        v["scenes"] = serde_json::json!([{"nodes": [0]}]);
    })
}

/// Builds bomb `name`.
fn bomb(name: &str) -> Vec<u8> {
    match name {
        "texture-100000x100000" => textured(&png_declaring(100_000, 100_000)),
        // POSITION: 1e9 vertices of 12 bytes over a 48-byte view.
        "accessor-count-past-buffer" => edit(|v| v["accessors"][0]["count"] = serde_json::json!(1_000_000_000u64)),
        // A stride of 252 bytes over 4 vertices: 808 bytes from a 48-byte view.
        "accessor-stride-past-buffer" => edit(|v| v["bufferViews"][0]["byteStride"] = serde_json::json!(252)),
        "indices-2^31" => edit(|v| v["accessors"][1]["count"] = serde_json::json!(1u64 << 31)),
        // The same without a bufferView: a sparse accessor is all zeros but for its few values.
        "sparse-indices-2^31" => sparse(1 << 31, false),
        "sparse-positions-1e8" => sparse(100_000_000, true),
        "node-chain-100000" => node_chain(100_000, false),
        // Short enough to stay under the depth cap, so the cycle itself is what stops it.
        "node-cycle-200" => node_chain(200, true),
        "cameras-100000" => edit(|v| {
            v["cameras"] = serde_json::json!([{"type": "perspective", "perspective": {"yfov": 0.8, "znear": 0.01}}]);
            let nodes: Vec<serde_json::Value> = (0..100_000).map(|_| serde_json::json!({"camera": 0})).collect();
            let count = nodes.len() + 1;
            v["nodes"].as_array_mut().unwrap().extend(nodes);
            v["scenes"] = serde_json::json!([{"nodes": (0..count).collect::<Vec<_>>()}]);
        }),
        "buffer-4e9-bytes-holding-4" => {
            edit(|v| v["buffers"][0] = serde_json::json!({"byteLength": 4_000_000_000u64, "uri": data_uri(&[0; 4])}))
        }
        // Under the 2 GiB file cap, so the data: URI is decoded (4 bytes) and found short.
        "data-uri-declaring-1.9e9-bytes" => {
            edit(|v| v["buffers"][0] = serde_json::json!({"byteLength": 1_900_000_000u64, "uri": data_uri(&[0; 4])}))
        }
        "glb-bin-chunk-declaring-4e9" => {
            let json = br#"{"asset":{"version":"2.0"},"buffers":[{"byteLength":4000000000}]}  "#;
            let mut glb = b"glTF".to_vec();
            glb.extend_from_slice(&2u32.to_le_bytes());
            glb.extend_from_slice(&((12 + 8 + json.len() + 8 + 4) as u32).to_le_bytes());
            glb.extend_from_slice(&(json.len() as u32).to_le_bytes());
            glb.extend_from_slice(b"JSON");
            glb.extend_from_slice(json);
            glb.extend_from_slice(&4_000_000_000u32.to_le_bytes());
            glb.extend_from_slice(b"BIN\0");
            glb.extend_from_slice(&[0; 4]);
            glb
        }
        other => panic!("no bomb {other}"),
    }
}

/// The quad with its POSITION (`positions`) or index accessor made sparse over no bufferView,
/// declaring `count` elements.
fn sparse(count: u64, positions: bool) -> Vec<u8> {
    let blob: Vec<u8> = [0u32].iter().flat_map(|i| i.to_le_bytes()).chain([0u8; 12]).collect();
    edit(|v| {
        v["buffers"]
            .as_array_mut()
            .unwrap()
            .push(serde_json::json!({"byteLength": blob.len(), "uri": data_uri(&blob)}));
        v["bufferViews"].as_array_mut().unwrap().push(serde_json::json!({"buffer": 1, "byteLength": 4}));
        v["bufferViews"]
            .as_array_mut()
            .unwrap()
            .push(serde_json::json!({"buffer": 1, "byteOffset": 4, "byteLength": 12}));
        let n = v["bufferViews"].as_array().unwrap().len();
        let acc = if positions { 0 } else { 1 };
        let a = &mut v["accessors"][acc];
        a.as_object_mut().unwrap().remove("bufferView");
        a["count"] = serde_json::json!(count);
        let values = if positions { n - 1 } else { n - 2 };
        a["sparse"] = serde_json::json!({"count": 1, "indices": {"bufferView": n - 2, "componentType": 5125},
            "values": {"bufferView": values}});
    })
}

const BOMBS: &[&str] = &[
    "texture-100000x100000",
    "accessor-count-past-buffer",
    "accessor-stride-past-buffer",
    "indices-2^31",
    "sparse-indices-2^31",
    "sparse-positions-1e8",
    "node-chain-100000",
    "node-cycle-200",
    "cameras-100000",
    "buffer-4e9-bytes-holding-4",
    "data-uri-declaring-1.9e9-bytes",
    "glb-bin-chunk-declaring-4e9",
];

/// One of `VmHWM`, `VmRSS`, `VmPeak`, `VmSize` of this process, KiB.
fn status_kib(key: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = s.lines().find(|l| l.starts_with(key)).unwrap_or_else(|| panic!("no {key} in /proc/self/status"));
    line[key.len() + 1..].trim().trim_end_matches("kB").trim().parse().unwrap()
}

/// Runs in the child process only: imports the bomb file named in [`CHILD_ENV`] (`name=path`) and
/// prints `BOMB <ms> <resident growth KiB> <address-space growth KiB> <file KiB> <outcome>: <message>`.
#[test]
fn measured_child() {
    let Ok(arg) = std::env::var(CHILD_ENV) else { return };
    let (name, path) = arg.split_once('=').unwrap();
    let bytes = std::fs::read(path).unwrap();
    // Start a new peak window at the current resident set ("5": reset VmHWM, Linux ≥ 4.0).
    std::fs::write("/proc/self/clear_refs", "5").unwrap();
    let (rss0, peak0) = (status_kib("VmRSS"), status_kib("VmPeak"));
    let start = Instant::now();
    let result = load_slice(&bytes, &NoExternal, name, &ImportLimits::default());
    let ms = start.elapsed().as_secs_f64() * 1e3;
    let (hwm, peak) = (status_kib("VmHWM"), status_kib("VmPeak"));
    let (outcome, message) = match &result {
        Ok(scene) => ("loaded", scene.warnings.join(" | ")),
        Err(e @ SceneError::ReaderPanic { .. }) => ("panicked", e.to_string()),
        Err(e) => ("refused", e.to_string()),
    };
    drop(result);
    println!(
        "BOMB {ms:.2} {} {} {} {outcome}: {message}",
        hwm.saturating_sub(rss0),
        peak.saturating_sub(peak0),
        bytes.len() / 1024
    );
}

struct Measured {
    ms: f64,
    rss_kib: u64,
    vm_kib: u64,
    file_kib: u64,
    outcome: String,
    message: String,
}

fn measure(name: &str) -> Measured {
    let file = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(file.path(), bomb(name)).unwrap();
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["bombs::measured_child", "--exact", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, format!("{name}={}", file.path().display()))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().find_map(|l| l.split_once("BOMB ").map(|x| x.1)).unwrap_or_else(|| {
        panic!("{name}: the child printed no result\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr))
    });
    let mut parts = line.splitn(5, ' ');
    let mut next = || parts.next().unwrap();
    let (ms, rss_kib, vm_kib, file_kib) =
        (next().parse().unwrap(), next().parse().unwrap(), next().parse().unwrap(), next().parse().unwrap());
    let (outcome, message) = next().split_once(": ").unwrap();
    Measured { ms, rss_kib, vm_kib, file_kib, outcome: outcome.into(), message: message.into() }
}

#[test]
fn bombs_are_refused_quickly_in_bounded_memory() {
    let mut failures = Vec::new();
    let mut table =
        String::from("bomb                              file KiB    ms  RSS+ KiB  VM+ KiB  outcome: message\n");
    for &name in BOMBS {
        let m = measure(name);
        table.push_str(&format!(
            "{name:<32} {:>9} {:>5.1} {:>9} {:>8}  {}: {}\n",
            m.file_kib, m.ms, m.rss_kib, m.vm_kib, m.outcome, m.message
        ));
        // A texture that cannot be used is left out with a warning; everything else is refused.
        let expected = if name.starts_with("texture") { "loaded" } else { "refused" };
        let want: &[&str] = match name {
            "texture-100000x100000" => &["100000×100000", "limit"],
            "accessor-count-past-buffer" | "accessor-stride-past-buffer" | "indices-2^31" => &["accessor", "bytes"],
            "sparse-indices-2^31" => &["triangles", "limit"],
            "sparse-positions-1e8" => &["vertices", "limit"],
            "node-chain-100000" => &["nesting depth", "limit"],
            "node-cycle-200" => &["reached twice"],
            "cameras-100000" => &["cameras", "limit"],
            "buffer-4e9-bytes-holding-4" => &["byteLength", "limit"],
            "data-uri-declaring-1.9e9-bytes" => &["holds 4 bytes", "1900000000"],
            "glb-bin-chunk-declaring-4e9" => &["BIN chunk declares 4000000000 bytes"],
            _ => &[],
        };
        if m.outcome != expected || !want.iter().all(|w| m.message.contains(w)) {
            failures.push(format!("{name}: {}: {} (want {expected}, mentioning {want:?})", m.outcome, m.message));
        }
        if m.ms > MAX_SECONDS * 1e3 || m.rss_kib > MAX_GROWTH_KIB || m.vm_kib > MAX_GROWTH_KIB {
            failures
                .push(format!("{name}: {:.1} ms, resident +{} KiB, address space +{} KiB", m.ms, m.rss_kib, m.vm_kib));
        }
    }
    println!("{table}");
    assert!(failures.is_empty(), "{}\n{table}", failures.join("\n"));
}

#[test]
fn textures_together_are_capped_too() {
    // Two different 64 × 64 images, each under the per-image cap, over the total cap together.
    let mut pngs = Vec::new();
    for shade in [10u8, 200] {
        let img = image::RgbaImage::from_pixel(64, 64, image::Rgba([shade, shade, shade, 255]));
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        pngs.push(png);
    }
    let mut v: serde_json::Value = serde_json::from_slice(&textured(&pngs[0])).unwrap();
    v["materials"][0]["emissiveTexture"] = serde_json::json!({"index": 1});
    v["materials"][0]["emissiveFactor"] = serde_json::json!([1.0, 1.0, 1.0]);
    v["textures"].as_array_mut().unwrap().push(serde_json::json!({"source": 1}));
    let b64 = base64::engine::general_purpose::STANDARD.encode(&pngs[1]);
    v["images"].as_array_mut().unwrap().push(serde_json::json!({"uri": format!("data:image/png;base64,{b64}")}));
    let bytes = v.to_string().into_bytes();
    let limits = ImportLimits { max_texture_pixels: 4096, max_total_texture_pixels: 6000, ..ImportLimits::default() };
    let scene = load_slice(&bytes, &NoExternal, "two.gltf", &limits).unwrap();
    assert_eq!(scene.textures.len(), 1, "{:?}", scene.warnings);
    assert!(scene.warnings.iter().any(|w| w.contains("all textures together")), "{:?}", scene.warnings);
    let roomy = ImportLimits { max_texture_pixels: 4096, max_total_texture_pixels: 8192, ..ImportLimits::default() };
    assert_eq!(load_slice(&bytes, &NoExternal, "two.gltf", &roomy).unwrap().textures.len(), 2);
}
