//! Decompression bombs and caps at the HTTP edge: files that declare far more than they hold
//! (accessors, indices, buffers, textures, node graphs, cameras) are each refused quickly with a
//! problem+json that names the reason, and the server's peak memory barely moves. The server runs
//! as a child process so that its own peak resident size (`VmHWM`) can be read.

use super::server::*;
use super::server_process::ChildServer;
use serde_json::{json, Value};
use std::io::{Read, Write};
use std::time::{Duration, Instant};

/// A GLB from its JSON and its BIN chunk (each padded to 4 bytes; lengths as given).
fn glb(doc: &Value, bin: &[u8]) -> Vec<u8> {
    let mut json = serde_json::to_vec(doc).unwrap();
    while !json.len().is_multiple_of(4) {
        json.push(b' ');
    }
    let mut bin = bin.to_vec();
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&json);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&bin);
    out
}

/// One emissive triangle: positions (36 bytes) then u16 indices (6 bytes) in the BIN chunk.
fn triangle() -> (Value, Vec<u8>) {
    let mut bin = Vec::new();
    for v in [[0f32, 0., 0.], [1., 0., 0.], [0., 1., 0.]] {
        for c in v {
            bin.extend_from_slice(&c.to_le_bytes());
        }
    }
    for i in [0u16, 1, 2] {
        bin.extend_from_slice(&i.to_le_bytes());
    }
    let doc = json!({
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "material": 0}]}],
        "materials": [{"emissiveFactor": [1, 1, 1]}],
        "buffers": [{"byteLength": 42}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 36},
            {"buffer": 0, "byteOffset": 36, "byteLength": 6}
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"}
        ]
    });
    (doc, bin)
}

/// A PNG that declares `w`×`h` pixels and holds almost none of them.
fn png_header(w: u32, h: u32) -> Vec<u8> {
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        // The CRC is not checked before the size is: zeros do.
        out.extend_from_slice(&crc32(kind, data).to_be_bytes());
    }
    fn crc32(kind: &[u8], data: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in kind.iter().chain(data) {
            c ^= u32::from(b);
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
        }
        !c
    }
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 6, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(&mut out, b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]);
    chunk(&mut out, b"IEND", &[]);
    out
}

/// The hostile uploads: (what, body, the problem type expected).
fn bombs() -> Vec<(&'static str, Vec<u8>, &'static str)> {
    let (base, bin) = triangle();
    let mut out = Vec::new();

    let mut d = base.clone();
    d["accessors"][0]["count"] = json!(1_000_000);
    out.push(("an accessor of 1e6 VEC3 over a 36-byte view", glb(&d, &bin), "invalid-scene"));

    let mut d = base.clone();
    d["accessors"][1]["count"] = json!(3_000_000_000u64);
    d["accessors"][1]["componentType"] = json!(5125);
    out.push(("3e9 declared indices", glb(&d, &bin), "invalid-scene"));

    let mut d = base.clone();
    d["buffers"][0]["byteLength"] = json!(4_000_000_000u64);
    out.push(("a 4 GB buffer declared over 44 bytes", glb(&d, &bin), "scene-too-large"));

    let mut d = base.clone();
    let n = 10_000;
    d["nodes"] = Value::Array(
        (0..n).map(|i| if i + 1 < n { json!({"children": [i + 1]}) } else { json!({"mesh": 0}) }).collect(),
    );
    out.push(("nodes nested 10 000 deep", glb(&d, &bin), "scene-too-large"));

    let mut d = base.clone();
    d["nodes"] = json!([{"mesh": 0, "children": [1]}, {"children": [0]}]);
    out.push(("a cycle in the node graph", glb(&d, &bin), "invalid-scene"));

    // A megabyte of `{},` is 300 000 objects: 100 MB once parsed, refused before parsing.
    let mut d = base.clone();
    let n = 300_000;
    d["nodes"] = Value::Array((0..n).map(|i| if i == 0 { json!({"mesh": 0}) } else { json!({}) }).collect());
    out.push(("300 000 empty nodes in 1 MB", glb(&d, &bin), "scene-too-large"));

    // Within the object cap, 60 000 instances of the mesh against a node cap of 50 000.
    let mut d = base.clone();
    let n = 60_000;
    d["nodes"] = Value::Array((0..n).map(|_| json!({"mesh": 0})).collect());
    d["scenes"][0]["nodes"] = Value::Array((0..n).map(|i| json!(i)).collect());
    out.push(("60 000 node instances", glb(&d, &bin), "scene-too-large"));

    let mut d = base.clone();
    let n = 5000;
    d["cameras"] = json!([{"type": "perspective", "perspective": {"yfov": 0.8, "znear": 0.1}}]);
    let mut nodes = vec![json!({"mesh": 0})];
    nodes.extend((0..n).map(|_| json!({"camera": 0, "translation": [0.3, 0.3, 2]})));
    d["scenes"][0]["nodes"] = Value::Array((0..=n).map(|i| json!(i)).collect());
    d["nodes"] = Value::Array(nodes);
    out.push(("5000 cameras", glb(&d, &bin), "scene-too-large"));

    // A GLB whose header claims 4 GiB.
    let mut g = glb(&base, &bin);
    g[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
    out.push(("a GLB header claiming 4 GiB", g, "invalid-scene"));
    out
}

#[test]
fn bombs_are_refused_quickly_with_bounded_memory() {
    let s = ChildServer::start(&["--workers", "1", "--max-nodes", "50000"]);
    // Warm up: one real job and one dry run, so the baseline includes a solve and a render.
    let id = submit_cornell(&s, SMALL);
    wait_state(&s, &id, "converged");
    assert_eq!(get(&s.url(&format!("/v1/jobs/{id}/image.png"))).status, 200);
    let before = s.status_kib("VmHWM");
    let url = s.url(&format!("/v1/jobs?{SMALL}"));
    let mut slowest = Duration::ZERO;
    for (what, body, kind) in bombs() {
        let t = Instant::now();
        let a = post(&url, "model/gltf-binary", &body);
        let took = t.elapsed();
        slowest = slowest.max(took);
        let p = a.problem(422, kind);
        conforms("Problem", &p);
        eprintln!(
            "{what} ({} bytes): {} in {:.1} ms, peak RSS {:.1} MiB — {}",
            body.len(),
            a.status,
            took.as_secs_f64() * 1e3,
            s.status_kib("VmHWM") as f64 / 1024.0,
            p["detail"]
        );
        assert!(took < Duration::from_secs(5), "{what} took {took:?}");
    }
    // A texture that declares 60 000 × 60 000 pixels is never decoded: the job is refused nothing,
    // the texture is dropped with a warning naming the limit.
    let (mut d, mut bin) = triangle();
    let png = png_header(60_000, 60_000);
    d["buffers"][0]["byteLength"] = json!(44 + png.len());
    d["bufferViews"].as_array_mut().unwrap().push(json!({"buffer": 0, "byteOffset": 44, "byteLength": png.len()}));
    d["images"] = json!([{"bufferView": 2, "mimeType": "image/png"}]);
    d["textures"] = json!([{"source": 0}]);
    d["materials"][0]["pbrMetallicRoughness"] = json!({"baseColorTexture": {"index": 0}});
    d["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"] = json!(0);
    bin.extend_from_slice(&[0, 0]);
    bin.extend_from_slice(&png);
    let t = Instant::now();
    let a = post(&s.url(&format!("/v1/jobs?dry_run=true&{SMALL}")), "model/gltf-binary", &glb(&d, &bin));
    let took = t.elapsed();
    assert_eq!(a.status, 200, "{}", String::from_utf8_lossy(&a.body));
    let warnings = a.json()["scene"]["warnings"].to_string();
    eprintln!("a 60000×60000 PNG texture: 200 (dry run) in {:.1} ms — {warnings}", took.as_secs_f64() * 1e3);
    assert!(warnings.contains("60000") && warnings.contains("limit"), "{warnings}");

    // A body that declares a terabyte is refused from its headers.
    let mut c = std::net::TcpStream::connect(s.addr).unwrap();
    let t = Instant::now();
    write!(
        c,
        "POST /v1/jobs HTTP/1.1\r\nHost: t\r\nContent-Type: model/gltf-binary\r\nContent-Length: 1000000000000\r\n\r\n"
    )
    .unwrap();
    c.set_read_timeout(Some(PATIENCE)).unwrap();
    let mut head = [0u8; 256];
    let n = c.read(&mut head).unwrap();
    let head = String::from_utf8_lossy(&head[..n]).into_owned();
    assert!(head.starts_with("HTTP/1.1 413") && head.contains("application/problem+json"), "{head}");
    eprintln!("Content-Length 1e12: 413 in {:.1} ms", t.elapsed().as_secs_f64() * 1e3);

    let after = s.status_kib("VmHWM");
    eprintln!(
        "server peak RSS {:.1} MiB before the bombs, {:.1} MiB after (slowest refusal {:.0} ms)",
        before as f64 / 1024.0,
        after as f64 / 1024.0,
        slowest.as_secs_f64() * 1e3
    );
    // The costliest refusal is a file within every cap but one, refused after real work (here 50 000
    // mesh instances, about 50 MB): a bound set by the caps, not by what the file declares.
    assert!(after - before < 96 << 10, "the bombs raised the peak by {} KiB", after - before);
    // And the server is fine.
    let id = submit_cornell(&s, SMALL);
    wait_state(&s, &id, "converged");
}

#[test]
fn the_scene_caps_are_configurable_and_named_in_the_refusal() {
    let (base, bin) = triangle();
    let mut deep = base.clone();
    deep["nodes"] = json!([{"children": [1]}, {"children": [2]}, {"children": [3]}, {"mesh": 0}]);
    let mut cams = base.clone();
    cams["cameras"] = json!([{"type": "perspective", "perspective": {"yfov": 0.8, "znear": 0.1}}]);
    cams["nodes"] = json!([{"mesh": 0}, {"camera": 0}, {"camera": 0}]);
    cams["scenes"][0]["nodes"] = json!([0, 1, 2]);
    let mut many = base.clone();
    many["nodes"] = json!([{"mesh": 0}, {"mesh": 0}, {"mesh": 0}, {"mesh": 0}]);
    many["scenes"][0]["nodes"] = json!([0, 1, 2, 3]);
    let s =
        ChildServer::start(&["--max-depth", "2", "--max-cameras", "1", "--max-nodes", "3", "--max-triangles", "1000"]);
    for (doc, limit, word) in [(&deep, 2, "depth"), (&cams, 1, "camera"), (&many, 3, "node")] {
        let p =
            post(&s.url("/v1/jobs?dry_run=true"), "model/gltf-binary", &glb(doc, &bin)).problem(422, "scene-too-large");
        assert_eq!(p["limit"], limit, "{p}");
        assert!(p["detail"].as_str().unwrap().contains(word), "{p}");
    }
    // Within the caps the same triangle is fine.
    let a = post(&s.url("/v1/jobs?dry_run=true"), "model/gltf-binary", &glb(&base, &bin));
    assert_eq!(a.status, 200, "{}", String::from_utf8_lossy(&a.body));
}
