//! The HTTP render service, run for real: each test starts a server on a loopback port (port 0) in
//! its own tokio runtime and drives it with a blocking HTTP client, as a user's script would.

use base64::Engine as _;
use hemirad::server::config::Config;
use hemirad::server::routes::{routes, OPENAPI_YAML};
use hemirad::server::{AppState, Server, Shared};
use serde_json::{json, Value};
use std::io::BufRead;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

/// Settings of the quick jobs: small enough that a solve takes a fraction of a second.
pub const SMALL: &str = "elements=2000&hemicube=32&width=64&height=48";
/// A job that would run for minutes: it is only ever cancelled or cut short.
pub const LONG: &str = "elements=16000&hemicube=128&threshold=0.000001&width=32&height=24";
/// How long a test waits for a state before failing (never a performance bound).
pub const PATIENCE: Duration = Duration::from_secs(60);

// ---------------------------------------------------------------------------------------------
// A server under test and an HTTP client.

pub struct TestServer {
    pub addr: SocketAddr,
    pub state: Shared,
    runtime: Option<tokio::runtime::Runtime>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    done: Option<tokio::task::JoinHandle<Result<(), hemirad::server::ServerError>>>,
}

/// Small limits and frequent snapshots, so that short solves still publish several.
pub fn test_config() -> Config {
    Config {
        listen: SocketAddr::from(([127, 0, 0, 1], 0)),
        workers: 1,
        render_threads: 1,
        queue: 4,
        max_jobs: 32,
        snapshot_interval: Duration::from_millis(20),
        shutdown_timeout: Duration::from_secs(3),
        max_solve_time: Duration::from_secs(120),
        ..Config::default()
    }
}

impl TestServer {
    pub fn start(config: Config) -> TestServer {
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let server = runtime.block_on(Server::bind(config)).unwrap();
        let addr = server.local_addr().unwrap();
        let state = server.state();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let done = runtime.spawn(server.run(async move {
            let _ = stopped.await;
        }));
        TestServer { addr, state, runtime: Some(runtime), stop: Some(stop), done: Some(done) }
    }

    /// The job's record as the store holds it.
    pub fn record(&self, id: &str) -> std::sync::Arc<hemirad::server::job::JobRecord> {
        let id = hemirad::server::job::JobId::parse(id).expect("a job id");
        let rt = self.runtime.as_ref().expect("a running server");
        rt.block_on(self.state.store.get(id)).expect("the store answers").expect("the job exists")
    }

    /// Tasks alive in the server's runtime (its accept loop, connections, job drivers, …).
    pub fn alive_tasks(&self) -> usize {
        self.runtime.as_ref().map_or(0, |rt| rt.metrics().num_alive_tasks())
    }

    /// Signals shutdown and waits for `run` to return; returns how long that took.
    pub fn shut_down(&mut self) -> Duration {
        let t = Instant::now();
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let (Some(rt), Some(done)) = (&self.runtime, self.done.take()) {
            let r = rt.block_on(async { tokio::time::timeout(PATIENCE, done).await });
            r.expect("the server did not stop").expect("the server task failed").expect("run returned an error");
        }
        t.elapsed()
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_timeout(Duration::from_secs(5));
        }
    }
}

/// A running service, in this process or another.
pub trait Service {
    fn addr(&self) -> SocketAddr;

    fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.addr(), path)
    }
}

impl Service for TestServer {
    fn addr(&self) -> SocketAddr {
        self.addr
    }
}

pub fn client() -> ureq::Agent {
    ureq::Agent::config_builder().http_status_as_error(false).timeout_global(Some(PATIENCE)).build().into()
}

/// A response, read whole.
pub struct Answer {
    pub status: u16,
    pub headers: axum::http::HeaderMap,
    pub body: Vec<u8>,
}

impl Answer {
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }

    pub fn header(&self, name: &str) -> Option<String> {
        self.headers.get(name).and_then(|v| v.to_str().ok()).map(str::to_owned)
    }

    /// Asserts an RFC 9457 problem with this status and type suffix; returns it.
    pub fn problem(&self, status: u16, kind: &str) -> Value {
        assert_eq!(self.status, status, "{}", String::from_utf8_lossy(&self.body));
        assert_eq!(self.header("content-type").as_deref(), Some("application/problem+json"));
        let p = self.json();
        assert_eq!(p["type"], format!("urn:hemirad:problem:{kind}"), "{p}");
        assert_eq!(p["status"], status);
        assert!(p["detail"].as_str().is_some_and(|d| !d.is_empty()), "{p}");
        p
    }
}

pub fn answer(r: Result<axum::http::Response<ureq::Body>, ureq::Error>) -> Answer {
    let mut r = r.expect("request failed");
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    let body = r.body_mut().with_config().limit(256 << 20).read_to_vec().unwrap();
    Answer { status, headers, body }
}

pub fn get(url: &str) -> Answer {
    answer(client().get(url).call())
}

pub fn get_with(url: &str, header: &str, value: &str) -> Answer {
    answer(client().get(url).header(header, value).call())
}

pub fn post(url: &str, content_type: &str, body: &[u8]) -> Answer {
    answer(client().post(url).header("Content-Type", content_type).send(body))
}

pub fn post_empty(url: &str) -> Answer {
    answer(client().post(url).send_empty())
}

pub fn delete(url: &str) -> Answer {
    answer(client().delete(url).call())
}

// ---------------------------------------------------------------------------------------------
// Scenes: the Cornell box as .gltf (data URI), .gltf + .bin, and .glb.

pub fn cornell_json() -> Value {
    serde_json::from_slice(hemirad::DEFAULT_SCENE).unwrap()
}

/// The Cornell box's buffer, decoded from its data URI.
pub fn cornell_bin() -> Vec<u8> {
    let doc = cornell_json();
    let uri = doc["buffers"][0]["uri"].as_str().unwrap();
    let b64 = uri.split_once(',').unwrap().1;
    base64::engine::general_purpose::STANDARD.decode(b64).unwrap()
}

/// The Cornell box with its buffer pointing at `uri` instead of a data URI.
pub fn cornell_with_buffer_uri(uri: &str) -> Vec<u8> {
    let mut doc = cornell_json();
    doc["buffers"][0]["uri"] = json!(uri);
    serde_json::to_vec(&doc).unwrap()
}

/// The Cornell box as a GLB: a JSON chunk and a BIN chunk, each padded to 4 bytes.
pub fn cornell_glb() -> Vec<u8> {
    let mut doc = cornell_json();
    let bin = cornell_bin();
    doc["buffers"][0] = json!({"byteLength": bin.len()});
    let mut json = serde_json::to_vec(&doc).unwrap();
    while !json.len().is_multiple_of(4) {
        json.push(b' ');
    }
    let mut bin_padded = bin.clone();
    while !bin_padded.len().is_multiple_of(4) {
        bin_padded.push(0);
    }
    let total = 12 + 8 + json.len() + 8 + bin_padded.len();
    let mut glb = Vec::with_capacity(total);
    glb.extend_from_slice(b"glTF");
    glb.extend_from_slice(&2u32.to_le_bytes());
    glb.extend_from_slice(&(total as u32).to_le_bytes());
    glb.extend_from_slice(&(json.len() as u32).to_le_bytes());
    glb.extend_from_slice(&0x4E4F_534Au32.to_le_bytes());
    glb.extend_from_slice(&json);
    glb.extend_from_slice(&(bin_padded.len() as u32).to_le_bytes());
    glb.extend_from_slice(&0x004E_4942u32.to_le_bytes());
    glb.extend_from_slice(&bin_padded);
    glb
}

pub const BOUNDARY: &str = "hemirad-test-boundary-7d3f";

/// A multipart/form-data body from (name, filename, content type, bytes).
pub fn multipart(parts: &[(&str, Option<&str>, &str, &[u8])]) -> Vec<u8> {
    let mut out = Vec::new();
    for (name, file, ct, bytes) in parts {
        out.extend_from_slice(format!("--{BOUNDARY}\r\n").as_bytes());
        match file {
            Some(f) => out.extend_from_slice(
                format!("Content-Disposition: form-data; name=\"{name}\"; filename=\"{f}\"\r\n").as_bytes(),
            ),
            None => out.extend_from_slice(format!("Content-Disposition: form-data; name=\"{name}\"\r\n").as_bytes()),
        }
        out.extend_from_slice(format!("Content-Type: {ct}\r\n\r\n").as_bytes());
        out.extend_from_slice(bytes);
        out.extend_from_slice(b"\r\n");
    }
    out.extend_from_slice(format!("--{BOUNDARY}--\r\n").as_bytes());
    out
}

pub fn multipart_type() -> String {
    format!("multipart/form-data; boundary={BOUNDARY}")
}

// ---------------------------------------------------------------------------------------------
// Job helpers.

/// Submits and asserts 202; returns the job JSON.
pub fn submit(s: &impl Service, query: &str, content_type: &str, body: &[u8]) -> Value {
    let a = post(&s.url(&format!("/v1/jobs?{query}")), content_type, body);
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let job = a.json();
    let id = job["id"].as_str().unwrap();
    assert_eq!(a.header("location"), Some(format!("/v1/jobs/{id}")));
    job
}

pub fn submit_cornell(s: &impl Service, query: &str) -> String {
    submit(s, query, "model/gltf+json", hemirad::DEFAULT_SCENE)["id"].as_str().unwrap().to_owned()
}

pub fn job(s: &impl Service, id: &str) -> Value {
    let a = get(&s.url(&format!("/v1/jobs/{id}")));
    assert_eq!(a.status, 200, "{}", String::from_utf8_lossy(&a.body));
    a.json()
}

/// Polls the job until `done` holds for it; fails after [`PATIENCE`].
pub fn wait_for(s: &impl Service, id: &str, what: &str, done: impl Fn(&Value) -> bool) -> Value {
    let t = Instant::now();
    loop {
        let j = job(s, id);
        if done(&j) {
            return j;
        }
        assert!(t.elapsed() < PATIENCE, "job {id} never became {what}: {j}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

pub fn wait_state(s: &impl Service, id: &str, state: &str) -> Value {
    wait_for(s, id, state, |j| j["state"] == state)
}

/// One Server-Sent Event.
#[derive(Debug)]
pub struct SseEvent {
    pub event: String,
    pub id: String,
    pub data: Value,
}

/// Reads a whole event stream (until the server ends it).
pub fn read_events(url: &str) -> Vec<SseEvent> {
    let mut res = client().get(url).call().unwrap();
    assert_eq!(res.status().as_u16(), 200);
    let ct = res.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_owned();
    assert!(ct.starts_with("text/event-stream"), "{ct}");
    let reader = std::io::BufReader::new(res.body_mut().as_reader());
    let mut events = Vec::new();
    let (mut event, mut id, mut data) = (String::new(), String::new(), String::new());
    for line in reader.lines() {
        let line = line.unwrap();
        if line.is_empty() {
            if !data.is_empty() {
                events.push(SseEvent {
                    event: std::mem::take(&mut event),
                    id: std::mem::take(&mut id),
                    data: serde_json::from_str(&data).unwrap(),
                });
            }
            data.clear();
            continue;
        }
        if let Some(v) = line.strip_prefix("event:") {
            event = v.trim().to_owned();
        } else if let Some(v) = line.strip_prefix("id:") {
            id = v.trim().to_owned();
        } else if let Some(v) = line.strip_prefix("data:") {
            data.push_str(v.trim_start());
        }
    }
    events
}

// ---------------------------------------------------------------------------------------------
// A validator for the subset of JSON Schema that api/openapi.yaml uses. It refuses any keyword
// it does not implement, so a schema can never pass by being misunderstood.

pub fn openapi() -> Value {
    serde_norway::from_str(OPENAPI_YAML).expect("api/openapi.yaml is not valid YAML")
}

fn resolve<'a>(doc: &'a Value, reference: &str) -> &'a Value {
    let path = reference.strip_prefix("#/").unwrap_or_else(|| panic!("only local refs: {reference}"));
    path.split('/').fold(doc, |v, k| &v[k])
}

fn type_ok(t: &str, v: &Value) -> bool {
    match t {
        "object" => v.is_object(),
        "array" => v.is_array(),
        "string" => v.is_string(),
        "integer" => v.is_i64() || v.is_u64(),
        "number" => v.is_number(),
        "boolean" => v.is_boolean(),
        "null" => v.is_null(),
        other => panic!("unknown type {other}"),
    }
}

pub fn check(doc: &Value, schema: &Value, v: &Value, at: &str) -> Result<(), String> {
    let Some(obj) = schema.as_object() else { return Err(format!("{at}: schema is not an object")) };
    if let Some(r) = obj.get("$ref") {
        return check(doc, resolve(doc, r.as_str().unwrap()), v, at);
    }
    for (k, s) in obj {
        match k.as_str() {
            "type" => {
                let types: Vec<&str> = match s {
                    Value::String(t) => vec![t.as_str()],
                    Value::Array(a) => a.iter().filter_map(Value::as_str).collect(),
                    _ => return Err(format!("{at}: bad type keyword")),
                };
                if !types.iter().any(|t| type_ok(t, v)) {
                    return Err(format!("{at}: {v} is not of type {types:?}"));
                }
            }
            "enum" => {
                if !s.as_array().unwrap().contains(v) {
                    return Err(format!("{at}: {v} is not one of {s}"));
                }
            }
            "required" => {
                for name in s.as_array().unwrap() {
                    let name = name.as_str().unwrap();
                    if v.is_object() && v.get(name).is_none() {
                        return Err(format!("{at}: missing {name}"));
                    }
                }
            }
            "properties" => {
                if let Some(o) = v.as_object() {
                    for (name, sub) in s.as_object().unwrap() {
                        if let Some(x) = o.get(name) {
                            check(doc, sub, x, &format!("{at}.{name}"))?;
                        }
                    }
                }
            }
            "additionalProperties" => {
                if let Some(o) = v.as_object() {
                    let known = obj.get("properties").and_then(Value::as_object);
                    for (name, x) in o {
                        if known.is_some_and(|k| k.contains_key(name)) {
                            continue;
                        }
                        match s {
                            Value::Bool(false) => return Err(format!("{at}: unexpected member {name}")),
                            Value::Bool(true) => {}
                            sub => check(doc, sub, x, &format!("{at}.{name}"))?,
                        }
                    }
                }
            }
            "items" => {
                if let Some(a) = v.as_array() {
                    for (i, x) in a.iter().enumerate() {
                        check(doc, s, x, &format!("{at}[{i}]"))?;
                    }
                }
            }
            "minimum" | "exclusiveMinimum" | "maximum" | "exclusiveMaximum" => {
                if let (Some(x), Some(b)) = (v.as_f64(), s.as_f64()) {
                    let ok = match k.as_str() {
                        "minimum" => x >= b,
                        "exclusiveMinimum" => x > b,
                        "maximum" => x <= b,
                        _ => x < b,
                    };
                    if !ok {
                        return Err(format!("{at}: {x} breaks {k} {b}"));
                    }
                }
            }
            "multipleOf" => {
                if let (Some(x), Some(m)) = (v.as_f64(), s.as_f64()) {
                    if (x / m).fract() != 0.0 {
                        return Err(format!("{at}: {x} is not a multiple of {m}"));
                    }
                }
            }
            "minLength" | "maxLength" => {
                if let (Some(x), Some(b)) = (v.as_str(), s.as_u64()) {
                    let n = x.chars().count() as u64;
                    if (k == "minLength" && n < b) || (k == "maxLength" && n > b) {
                        return Err(format!("{at}: length {n} breaks {k} {b}"));
                    }
                }
            }
            "format" => {
                if let Some(x) = v.as_str() {
                    let ok = match s.as_str().unwrap() {
                        "uuid" => x.len() == 36 && x.chars().filter(|&c| c == '-').count() == 4,
                        "date-time" => x.len() >= 20 && x.as_bytes()[10] == b'T' && x.ends_with('Z'),
                        _ => true,
                    };
                    if !ok {
                        return Err(format!("{at}: {x:?} is not a {s}"));
                    }
                }
            }
            "oneOf" => {
                let matching = s.as_array().unwrap().iter().filter(|sub| check(doc, sub, v, at).is_ok()).count();
                if matching != 1 {
                    return Err(format!("{at}: {v} matches {matching} of the oneOf schemas, not one"));
                }
            }
            "const" => {
                if v != s {
                    return Err(format!("{at}: {v} is not {s}"));
                }
            }
            "description" | "title" | "contentMediaType" | "default" => {}
            other => return Err(format!("{at}: the test validator does not implement keyword {other}")),
        }
    }
    Ok(())
}

/// Checks `v` against `#/components/schemas/{name}`.
pub fn conforms(name: &str, v: &Value) {
    let doc = openapi();
    let schema = &doc["components"]["schemas"][name];
    assert!(schema.is_object(), "no schema {name}");
    if let Err(e) = check(&doc, schema, v, name) {
        panic!("response does not match the OpenAPI schema {name}: {e}\n{v:#}");
    }
}

pub fn decode_png(bytes: &[u8]) -> image::RgbImage {
    image::load_from_memory_with_format(bytes, image::ImageFormat::Png).unwrap().to_rgb8()
}

pub fn exr_pixels(bytes: &[u8]) -> hemirad::render::LinearImage {
    hemirad::output::decode_exr(bytes).unwrap()
}

// ---------------------------------------------------------------------------------------------
// The tests.

#[test]
fn cornell_as_gltf_glb_and_multipart_converges_to_the_clis_images() {
    let s = TestServer::start(test_config());
    let bin = cornell_bin();
    let split = cornell_with_buffer_uri("cornell.bin");
    let multi = multipart(&[
        ("scene", Some("cornell.gltf"), "model/gltf+json", &split),
        ("file", Some("cornell.bin"), "application/octet-stream", &bin),
    ]);
    let ids = [
        submit(&s, SMALL, "model/gltf+json", hemirad::DEFAULT_SCENE),
        submit(&s, SMALL, "model/gltf-binary", &cornell_glb()),
        submit(&s, SMALL, &multipart_type(), &multi),
    ]
    .map(|j| {
        conforms("Job", &j);
        assert!(j["state"] == "queued" || j["state"] == "running", "{j}");
        j["id"].as_str().unwrap().to_owned()
    });

    // The same solve through the command line.
    let dir = tempfile::tempdir().unwrap();
    let (png_path, exr_path) = (dir.path().join("c.png"), dir.path().join("c.exr"));
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_hemirad"))
        .args(["render", "-q", "--elements", "2000", "--hemicube", "32", "--width", "64", "--height", "48"])
        .arg("-o")
        .arg(&png_path)
        .arg("-o")
        .arg(&exr_path)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cli_exr = exr_pixels(&std::fs::read(&exr_path).unwrap());
    let cli_png = decode_png(&std::fs::read(&png_path).unwrap());

    for id in &ids {
        let j = wait_for(&s, id, "finished", |j| j["finished_at"].is_string());
        let p = &j["progress"];
        eprintln!("job {id}: {} after {} shots, {:.3} s of solving", j["state"], p["shots"], p["elapsed_seconds"]);
        assert_eq!(j["state"], "converged", "{j}");
        assert_eq!(j["stop_reason"], "converged");
        assert!(j["progress"]["unshot_fraction"].as_f64().unwrap() <= 0.01);
        assert!(j["expires_at"].is_string(), "a finished job states its expiry: {j}");
        conforms("Job", &j);
        let exr = get(&s.url(&format!("/v1/jobs/{id}/image.exr")));
        assert_eq!(exr.status, 200);
        assert_eq!(exr.header("content-type").as_deref(), Some("image/x-exr"));
        let img = exr_pixels(&exr.body);
        assert_eq!((img.width, img.height), (64, 48));
        // Solves are deterministic, so the pixels are the CLI's exactly.
        assert!(img.pixels == cli_exr.pixels, "job {id}: EXR differs from the CLI's");
        let png = get(&s.url(&format!("/v1/jobs/{id}/image.png")));
        assert_eq!(png.status, 200);
        assert_eq!(png.header("content-type").as_deref(), Some("image/png"));
        assert!(decode_png(&png.body) == cli_png, "job {id}: PNG differs from the CLI's");
        let report = get(&s.url(&format!("/v1/jobs/{id}/report.json")));
        assert_eq!(report.status, 200);
        let r = report.json();
        conforms("Report", &r);
        assert_eq!(r["stop_reason"], "converged");
        assert_eq!(r["surfaces"].as_array().unwrap().len(), 8);
    }
    let list = get(&s.url("/v1/jobs?state=converged"));
    assert_eq!(list.status, 200);
    let l = list.json();
    conforms("JobList", &l);
    assert_eq!(l["jobs"].as_array().unwrap().len(), 3);
    assert_eq!(get(&s.url("/v1/jobs?limit=1")).json()["jobs"].as_array().unwrap().len(), 1);
    let too_many = get(&s.url("/v1/jobs?limit=1001"));
    assert_eq!(too_many.status, 422);
    assert!(too_many.json()["detail"].as_str().unwrap().contains("at most 1000"));
    // The multipart job names its scene after the uploaded file.
    assert_eq!(job(&s, &ids[2])["scene"]["file"], "cornell.gltf");
}

#[test]
fn events_arrive_in_order_and_end_with_the_final_state() {
    let s = TestServer::start(test_config());
    // Long enough for several 20 ms snapshots.
    let id = submit_cornell(&s, "elements=3000&hemicube=64&threshold=0.002&width=32&height=24");
    let events = read_events(&s.url(&format!("/v1/jobs/{id}/events")));
    assert!(events.len() >= 3, "{events:?}");
    assert_eq!(events[0].event, "state");
    let last = events.last().unwrap();
    assert_eq!(last.event, "state");
    assert_eq!(last.data["state"], "converged");
    conforms("Job", &last.data);
    let rank = |s: &str| ["queued", "running", "converged"].iter().position(|x| *x == s).unwrap();
    let (mut state, mut shots, mut snapshot, mut revision) = (0, 0, 0, 0);
    let mut progress_events = 0;
    for (i, e) in events.iter().enumerate() {
        let r = rank(e.data["state"].as_str().unwrap());
        assert!(r >= state, "state went back: {events:?}");
        state = r;
        let rev: u64 = e.id.parse().unwrap();
        assert!(i == 0 || rev > revision, "ids must grow: {events:?}");
        revision = rev;
        let p = if e.event == "progress" {
            progress_events += 1;
            &e.data
        } else {
            &e.data["progress"]
        };
        let (sh, sn) = (p["shots"].as_u64().unwrap(), p["snapshot"].as_u64().unwrap());
        assert!(sh >= shots && sn >= snapshot, "progress went back: {events:?}");
        (shots, snapshot) = (sh, sn);
    }
    assert!(progress_events >= 2, "expected several progress events: {events:?}");
    assert!(events.iter().any(|e| e.event == "state" && e.data["state"] == "running"), "{events:?}");
    // A finished job's stream is its final state alone.
    let again = read_events(&s.url(&format!("/v1/jobs/{id}/events")));
    assert_eq!(again.len(), 1);
    assert_eq!(again[0].data["state"], "converged");
}

#[test]
fn cancel_stops_a_long_job_promptly_and_keeps_its_snapshot() {
    let s = TestServer::start(test_config());
    let id = submit_cornell(&s, LONG);
    wait_for(&s, &id, "running with shots", |j| j["state"] == "running" && j["progress"]["shots"].as_u64() > Some(0));
    let t = Instant::now();
    let a = post_empty(&s.url(&format!("/v1/jobs/{id}/cancel")));
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let j = wait_state(&s, &id, "cancelled");
    let latency = t.elapsed();
    eprintln!("cancel → cancelled in {:.1} ms", latency.as_secs_f64() * 1e3);
    // The issue asks for "within a second"; the slack covers a loaded test machine.
    assert!(latency < Duration::from_secs(5), "{latency:?}");
    assert_eq!(j["stop_reason"], "cancelled");
    assert_eq!(j["reason"], "cancelled by request");
    // Idempotent: a second cancel changes nothing.
    let again = post_empty(&s.url(&format!("/v1/jobs/{id}/cancel")));
    assert_eq!(again.status, 200);
    assert_eq!(again.json()["state"], "cancelled");
    // The last snapshot stays viewable.
    let png = get(&s.url(&format!("/v1/jobs/{id}/image.png")));
    assert_eq!(png.status, 200);
    assert_eq!(decode_png(&png.body).dimensions(), (32, 24));
    let r = get(&s.url(&format!("/v1/jobs/{id}/report.json"))).json();
    assert_eq!(r["stop_reason"], "cancelled");
    // Delete removes it.
    assert_eq!(delete(&s.url(&format!("/v1/jobs/{id}"))).status, 204);
    get(&s.url(&format!("/v1/jobs/{id}"))).problem(404, "no-such-job");
    delete(&s.url(&format!("/v1/jobs/{id}"))).problem(404, "no-such-job");
}

#[test]
fn a_full_queue_answers_503_with_retry_after() {
    let s = TestServer::start(Config { workers: 1, queue: 1, ..test_config() });
    let running = submit_cornell(&s, LONG);
    wait_state(&s, &running, "running");
    let queued = submit_cornell(&s, LONG);
    assert_eq!(job(&s, &queued)["state"], "queued");
    // A queued job has no image yet.
    let a = get(&s.url(&format!("/v1/jobs/{queued}/image.png")));
    a.problem(409, "not-ready");
    assert!(a.header("retry-after").is_some());

    let full = post(&s.url(&format!("/v1/jobs?{SMALL}")), "model/gltf+json", hemirad::DEFAULT_SCENE);
    let p = full.problem(503, "queue-full");
    assert_eq!(p["limit"], 1);
    let retry: u64 = full.header("retry-after").expect("Retry-After").parse().unwrap();
    assert!(retry >= 1);
    let ready = get(&s.url("/readyz"));
    ready.problem(503, "queue-full");
    assert!(ready.header("retry-after").is_some());
    let m = String::from_utf8(get(&s.url("/metrics")).body).unwrap();
    assert!(m.contains("hemirad_jobs_rejected_full_total 1"), "{m}");
    assert!(m.contains("hemirad_jobs{state=\"queued\"} 1"), "{m}");
    assert!(m.contains("hemirad_jobs{state=\"running\"} 1"), "{m}");

    // Cancelling the queued job first: it never starts.
    assert_eq!(post_empty(&s.url(&format!("/v1/jobs/{queued}/cancel"))).status, 202);
    let q = wait_state(&s, &queued, "cancelled");
    assert!(q["started_at"].is_null(), "{q}");
    assert_eq!(post_empty(&s.url(&format!("/v1/jobs/{running}/cancel"))).status, 202);
    wait_state(&s, &running, "cancelled");
    let t = Instant::now();
    while get(&s.url("/readyz")).status != 200 {
        assert!(t.elapsed() < PATIENCE, "never ready again");
        std::thread::sleep(Duration::from_millis(10));
    }
    let r = get(&s.url("/readyz")).json();
    conforms("Readiness", &r);
    let id = submit_cornell(&s, SMALL);
    wait_state(&s, &id, "converged");
}

#[test]
fn hostile_and_broken_uploads_get_problems_while_a_job_carries_on() {
    let config = Config { workers: 1, max_body_bytes: 256 << 10, ..test_config() };
    let s = TestServer::start(config);
    // A job that keeps solving through all of this (cut short by its time limit).
    let busy = submit_cornell(&s, "elements=8000&hemicube=64&threshold=1e-100&time_limit=3&width=16&height=12");
    wait_state(&s, &busy, "running");
    let url = s.url(&format!("/v1/jobs?{SMALL}"));
    let shots_before = job(&s, &busy)["progress"]["shots"].as_u64().unwrap();

    let garbage: Vec<u8> = (0..5000u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
    let p = post(&url, "model/gltf-binary", &garbage).problem(422, "invalid-scene");
    assert!(p["detail"].as_str().unwrap().contains("not a valid glTF"), "{p}");
    let glb = cornell_glb();
    let p = post(&url, "model/gltf-binary", &glb[..glb.len() / 2]).problem(422, "invalid-scene");
    eprintln!("truncated .glb: {}", p["detail"]);
    post(&url, "model/gltf+json", b"{\"asset\": {\"version\": \"2.0\"").problem(422, "invalid-scene");
    post(&url, "model/gltf+json", b"").problem(422, "invalid-scene");

    // Buffer URIs that point outside the upload.
    for (uri, needle) in [
        ("/etc/passwd", "absolute"),
        ("../x.bin", ".."),
        ("http://example.com/cornell.bin", "scheme"),
        ("file:///etc/passwd", "scheme"),
        ("%2Fetc%2Fpasswd", "absolute"),
        ("%FF.bin", "UTF-8"),
        ("cornell.bin", "external files are not available"),
    ] {
        let p = post(&url, "model/gltf+json", &cornell_with_buffer_uri(uri)).problem(422, "invalid-scene");
        let d = p["detail"].as_str().unwrap();
        assert!(d.contains(needle) && d.contains(uri), "{uri}: {d}");
    }
    // In a multipart upload too, and a reference to a part that was not sent.
    let bin = cornell_bin();
    for (uri, needle) in [("../cornell.bin", ".."), ("/etc/passwd", "absolute"), ("other.bin", "no uploaded file")] {
        let body = multipart(&[
            ("scene", Some("s.gltf"), "model/gltf+json", &cornell_with_buffer_uri(uri)),
            ("file", Some("cornell.bin"), "application/octet-stream", &bin),
        ]);
        let p = post(&url, &multipart_type(), &body).problem(422, "invalid-scene");
        assert!(p["detail"].as_str().unwrap().contains(needle), "{uri}: {p}");
    }
    // A part may not be named so as to escape, nor may the scene part be missing.
    let body = multipart(&[
        ("scene", Some("s.gltf"), "model/gltf+json", &cornell_with_buffer_uri("cornell.bin")),
        ("file", Some("../cornell.bin"), "application/octet-stream", &bin),
    ]);
    post(&url, &multipart_type(), &body).problem(422, "unprocessable");
    let body = multipart(&[("file", Some("cornell.bin"), "application/octet-stream", &bin)]);
    post(&url, &multipart_type(), &body).problem(422, "unprocessable");
    post(&url, "multipart/form-data", b"--x\r\n").problem(400, "bad-request");
    // A settings part with a bad value is refused even when the query gives that setting too.
    let body = multipart(&[
        ("scene", Some("s.gltf"), "model/gltf+json", hemirad::DEFAULT_SCENE),
        ("settings", None, "application/json", br#"{"width": "wide"}"#),
    ]);
    let p = post(&format!("{url}&width=64"), &multipart_type(), &body).problem(422, "unprocessable");
    assert!(p["detail"].as_str().unwrap().contains("settings part"), "{p}");
    // `null` is not a value there either (the document's SettingsInput has none).
    let body = multipart(&[
        ("scene", Some("s.gltf"), "model/gltf+json", hemirad::DEFAULT_SCENE),
        ("settings", None, "application/json", br#"{"width": null}"#),
    ]);
    let p = post(&format!("{url}&width=64"), &multipart_type(), &body).problem(422, "unprocessable");
    assert!(p["detail"].as_str().unwrap().contains("null"), "{p}");
    // Nor a value out of range.
    let body = multipart(&[
        ("scene", Some("s.gltf"), "model/gltf+json", hemirad::DEFAULT_SCENE),
        ("settings", None, "application/json", br#"{"width": 0}"#),
    ]);
    let p = post(&format!("{url}&width=64"), &multipart_type(), &body).problem(422, "invalid-setting");
    assert_eq!(p["setting"], "width", "{p}");
    assert!(p["detail"].as_str().unwrap().contains("settings part"), "{p}");

    // Size and media type.
    let big = vec![b' '; 300 << 10];
    let p = post(&url, "model/gltf+json", &big).problem(413, "body-too-large");
    assert_eq!(p["limit"], 256 << 10);
    let big_multi = multipart(&[("scene", Some("s.gltf"), "model/gltf+json", &big)]);
    post(&url, &multipart_type(), &big_multi).problem(413, "body-too-large");
    post(&url, "text/plain", hemirad::DEFAULT_SCENE).problem(415, "unsupported-media-type");
    post(&url, "application/json", hemirad::DEFAULT_SCENE).problem(415, "unsupported-media-type");

    // Settings out of range, or unknown.
    for (q, setting) in
        [("hemicube=33", "hemicube"), ("elements=999999999", "elements"), ("time_limit=100000", "time_limit")]
    {
        let p = post(&s.url(&format!("/v1/jobs?{q}")), "model/gltf+json", hemirad::DEFAULT_SCENE)
            .problem(422, "invalid-setting");
        assert_eq!(p["setting"], setting, "{p}");
    }
    let p = post(&s.url("/v1/jobs?elements=999999999"), "model/gltf+json", hemirad::DEFAULT_SCENE).json();
    assert!(p["detail"].as_str().unwrap().contains("200000"), "the cap is named: {p}");
    post(&s.url("/v1/jobs?colour=red"), "model/gltf+json", hemirad::DEFAULT_SCENE).problem(422, "unprocessable");
    post(&s.url("/v1/jobs?width=wide"), "model/gltf+json", hemirad::DEFAULT_SCENE).problem(422, "unprocessable");
    post(&s.url("/v1/jobs?camera=5"), "model/gltf+json", hemirad::DEFAULT_SCENE).problem(422, "invalid-scene");

    // Unknown jobs and routes.
    get(&s.url("/v1/jobs/not-a-job")).problem(404, "no-such-job");
    get(&s.url("/v1/jobs/0190a0a0-0000-7000-8000-000000000000/image.png")).problem(404, "no-such-job");
    get(&s.url("/v2/jobs")).problem(404, "no-route");
    let a = answer(client().put(&s.url("/v1/jobs")).send(&b""[..]));
    a.problem(405, "method-not-allowed");
    assert!(a.header("allow").is_some_and(|v| v.contains("POST")));

    // Every error carried a request id; the busy job went on solving and ended by its time limit.
    assert!(get(&s.url("/v2")).header("x-request-id").is_some_and(|v| !v.is_empty()));
    let j = wait_for(&s, &busy, "finished", |j| j["finished_at"].is_string());
    assert_eq!(j["state"], "stopped", "{j}");
    assert_eq!(j["stop_reason"], "time_limit");
    assert!(j["progress"]["shots"].as_u64().unwrap() > shots_before, "{j}");
}

#[test]
fn a_triangle_cap_is_refused_with_its_limit() {
    let mut config = test_config();
    config.import.max_triangles = 10;
    let s = TestServer::start(config);
    let p = post(&s.url(&format!("/v1/jobs?{SMALL}")), "model/gltf+json", hemirad::DEFAULT_SCENE)
        .problem(422, "scene-too-large");
    assert_eq!(p["limit"], 10);
    assert!(p["detail"].as_str().unwrap().contains("triangles"), "{p}");
    conforms("Problem", &p);
}

#[test]
fn etags_make_polling_cheap_and_views_rerender_without_solving() {
    let s = TestServer::start(test_config());
    let id = submit_cornell(&s, SMALL);
    let j = wait_state(&s, &id, "converged");
    let shots = j["progress"]["shots"].as_u64().unwrap();
    let url = s.url(&format!("/v1/jobs/{id}/image.png"));
    let first = get(&url);
    assert_eq!(first.status, 200);
    let tag = first.header("etag").unwrap();
    let again = get_with(&url, "If-None-Match", &tag);
    assert_eq!(again.status, 304);
    assert!(again.body.is_empty());
    assert_eq!(again.header("etag"), Some(tag.clone()));

    // New views of the same solution: other sizes and exposures, no new shots.
    let small = get(&format!("{url}?width=32"));
    assert_eq!(small.status, 200);
    assert_eq!(decode_png(&small.body).dimensions(), (32, 24));
    assert_ne!(small.header("etag"), Some(tag.clone()));
    let dark = get(&format!("{url}?exposure=-3&tonemap=clamp"));
    assert_eq!(dark.status, 200);
    let mean = |b: &[u8]| decode_png(b).pixels().map(|p| u64::from(p[1])).sum::<u64>();
    assert!(mean(&dark.body) < mean(&first.body), "-3 stops is darker than auto exposure");
    let exr = get(&s.url(&format!("/v1/jobs/{id}/image.exr?width=20&height=10")));
    let img = exr_pixels(&exr.body);
    assert_eq!((img.width, img.height), (20, 10));
    assert_eq!(job(&s, &id)["progress"]["shots"].as_u64().unwrap(), shots);
    get(&format!("{url}?width=100000")).problem(422, "unprocessable");
    get(&format!("{url}?exposure=bright")).problem(422, "unprocessable");
    get(&format!("{url}?size=3")).problem(422, "unprocessable");

    // The job and its report have validators too.
    let j = get(&s.url(&format!("/v1/jobs/{id}")));
    let jt = j.header("etag").unwrap();
    assert_eq!(get_with(&s.url(&format!("/v1/jobs/{id}")), "If-None-Match", &jt).status, 304);
    let r = get(&s.url(&format!("/v1/jobs/{id}/report.json")));
    let rt = r.header("etag").unwrap();
    assert_eq!(get_with(&s.url(&format!("/v1/jobs/{id}/report.json")), "If-None-Match", &rt).status, 304);
}

/// `scene.glb` is the CLI's bake of the same solve byte for byte, with the job's `bake` setting,
/// and polls with its ETag like the images.
#[test]
fn the_baked_scene_is_the_clis_and_has_a_validator() {
    let s = TestServer::start(test_config());
    let id = submit_cornell(&s, &format!("{SMALL}&bake=irradiance"));
    let j = wait_state(&s, &id, "converged");
    conforms("Job", &j);
    assert_eq!(j["settings"]["bake"], "irradiance");
    assert_eq!(j["links"]["scene_glb"], format!("/v1/jobs/{id}/scene.glb"));
    let url = s.url(&format!("/v1/jobs/{id}/scene.glb"));
    let glb = get(&url);
    assert_eq!(glb.status, 200);
    assert_eq!(glb.header("content-type").as_deref(), Some("model/gltf-binary"));
    let tag = glb.header("etag").unwrap();
    let again = get_with(&url, "If-None-Match", &tag);
    assert_eq!((again.status, again.body.is_empty()), (304, true));

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.glb");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_hemirad"))
        .args(["render", "-q", "--elements", "2000", "--hemicube", "32", "--width", "64", "--height", "48"])
        .args(["--bake", "irradiance", "-o"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(glb.body == std::fs::read(&path).unwrap(), "the served bake differs from the CLI's");
    let gltf = gltf::Gltf::from_slice(&glb.body).unwrap();
    let json = gltf.document.as_json();
    assert!(json.materials.iter().all(|m| m.extras.as_ref().is_some_and(|e| e.get().contains("irradiance"))));
    get(&s.url("/v1/jobs/0190a0a0-0000-7000-8000-000000000000/scene.glb")).problem(404, "no-such-job");
}

#[test]
fn idempotency_keys_replay_and_dry_runs_do_not_queue() {
    let s = TestServer::start(test_config());
    let dry = post(&s.url(&format!("/v1/jobs?dry_run=true&{SMALL}")), "model/gltf-binary", &cornell_glb());
    assert_eq!(dry.status, 200, "{}", String::from_utf8_lossy(&dry.body));
    let d = dry.json();
    conforms("DryRun", &d);
    assert_eq!(d["valid"], true);
    assert_eq!(d["scene"]["triangles"], 32);
    assert_eq!(d["scene"]["emitters"], 1);
    assert!(d["scene"]["elements"].as_u64().unwrap() > 1000);
    assert_eq!(get(&s.url("/v1/jobs")).json()["jobs"].as_array().unwrap().len(), 0, "a dry run queues nothing");
    post(&s.url("/v1/jobs?dry_run=true&hemicube=3"), "model/gltf+json", hemirad::DEFAULT_SCENE)
        .problem(422, "invalid-setting");

    let send = |key: &str, query: &str| {
        answer(
            client()
                .post(&s.url(&format!("/v1/jobs?{query}")))
                .header("Content-Type", "model/gltf+json")
                .header("Idempotency-Key", key)
                .send(hemirad::DEFAULT_SCENE),
        )
    };
    let a = send("key-1", SMALL);
    assert_eq!(a.status, 202);
    let b = send("key-1", SMALL);
    assert_eq!(b.status, 202);
    assert_eq!(a.json()["id"], b.json()["id"]);
    assert_eq!(b.header("idempotent-replayed").as_deref(), Some("true"));
    assert_eq!(a.header("idempotent-replayed"), None);
    send("key-1", "elements=1500&hemicube=32").problem(422, "idempotency-key-reused");
    let c = send("key-2", SMALL);
    assert_ne!(c.json()["id"], a.json()["id"]);
    // The document's pattern is visible ASCII, 1 to 255 characters: the server says the same.
    for bad in ["key 3".to_owned(), "k".repeat(256)] {
        send(&bad, SMALL).problem(400, "bad-request");
    }
    assert_eq!(send(&"~".repeat(255), SMALL).status, 202);
    assert_eq!(get(&s.url("/v1/jobs")).json()["jobs"].as_array().unwrap().len(), 3);
}

#[test]
fn health_metrics_and_the_healthcheck_command() {
    let s = TestServer::start(test_config());
    let h = get(&s.url("/healthz"));
    assert_eq!(h.status, 200);
    conforms("Health", &h.json());
    let id = submit_cornell(&s, SMALL);
    wait_state(&s, &id, "converged");
    let m = get(&s.url("/metrics"));
    assert_eq!(m.status, 200);
    assert!(m.header("content-type").unwrap().starts_with("application/openmetrics-text"));
    let text = String::from_utf8(m.body).unwrap();
    for needle in [
        "hemirad_jobs{state=\"converged\"} 1",
        "hemirad_jobs_submitted_total 1",
        "hemirad_jobs_finished_total{state=\"converged\"} 1",
        "hemirad_solve_seconds_count 1",
        "route=\"/v1/jobs/{id}\"",
    ] {
        assert!(text.contains(needle), "{needle} missing from\n{text}");
    }
    let shots = job(&s, &id)["progress"]["shots"].as_u64().unwrap();
    assert!(text.contains(&format!("hemirad_solver_shots_total {shots}")), "{text}");

    let hc = |addr: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_hemirad"))
            .args(["healthcheck", "--listen", addr])
            .env_remove("HEMIRAD_LISTEN")
            .output()
            .unwrap()
    };
    let ok = hc(&s.addr.to_string());
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    // The same port on the unspecified address means this machine.
    assert!(hc(&format!("0.0.0.0:{}", s.addr.port())).status.success());
    let closed = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
    assert!(!hc(&closed.to_string()).status.success(), "nothing listens there");
}

#[test]
fn finished_jobs_expire_after_their_retention() {
    let s = TestServer::start(Config { retention: Duration::from_secs(1), ..test_config() });
    let id = submit_cornell(&s, SMALL);
    let j = wait_state(&s, &id, "converged");
    assert_eq!(j["retention_seconds"], 1);
    assert!(j["expires_at"].is_string());
    let t = Instant::now();
    while get(&s.url(&format!("/v1/jobs/{id}"))).status != 404 {
        assert!(t.elapsed() < PATIENCE, "the job never expired");
        std::thread::sleep(Duration::from_millis(50));
    }
    get(&s.url(&format!("/v1/jobs/{id}/image.png"))).problem(404, "no-such-job");
}

#[test]
fn shutdown_ends_event_streams_and_cancels_jobs() {
    let mut s = TestServer::start(test_config());
    let id = submit_cornell(&s, LONG);
    let queued = submit_cornell(&s, LONG);
    wait_state(&s, &id, "running");
    let url = s.url(&format!("/v1/jobs/{id}/events"));
    let reader = std::thread::spawn(move || read_events(&url));
    // Let the stream open before shutting down.
    std::thread::sleep(Duration::from_millis(200));
    let took = s.shut_down();
    eprintln!("graceful shutdown with an open event stream took {:.0} ms", took.as_secs_f64() * 1e3);
    let events = reader.join().unwrap();
    assert!(!events.is_empty());
    for (job, reason) in [(&id, "the server shut down"), (&queued, "the server shut down")] {
        let r = s.record(job);
        assert_eq!(r.state.as_str(), "cancelled", "{job}");
        assert_eq!(r.reason.as_deref(), Some(reason));
    }
    // The listener is closed.
    assert!(std::net::TcpStream::connect_timeout(&s.addr, Duration::from_secs(1)).is_err());
}

#[tokio::test]
async fn the_openapi_document_and_the_router_agree() {
    use tower::ServiceExt as _;
    let doc = openapi();
    assert_eq!(doc["openapi"], "3.1.0");
    let mut documented = Vec::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for method in item.as_object().unwrap().keys() {
            if ["get", "post", "put", "patch", "delete"].contains(&method.as_str()) {
                documented.push((method.to_uppercase(), path.clone()));
            }
        }
    }
    let mut served: Vec<(String, String)> = routes().into_iter().map(|(m, p)| (m.to_string(), p)).collect();
    documented.sort();
    served.sort();
    assert_eq!(documented, served, "api/openapi.yaml and the router list different operations");

    // A submission links to every operation on the job it created (so that generic clients can
    // follow one from the other), with the id from its body.
    let links = doc["paths"]["/v1/jobs"]["post"]["responses"]["202"]["links"].as_object().expect("links");
    for (path, item) in doc["paths"].as_object().unwrap() {
        if !path.contains("{id}") {
            continue;
        }
        for op in item.as_object().unwrap().values().filter_map(|o| o["operationId"].as_str()) {
            let link = links.get(op).unwrap_or_else(|| panic!("submitJob's 202 has no link to {op}"));
            assert_eq!(link["operationId"], op);
            assert_eq!(link["parameters"]["id"], "$response.body#/id", "{op}");
        }
    }

    // Every listed operation is routed, and every other method on those paths is 405.
    let app = hemirad::server::app(AppState::new(test_config()).unwrap());
    let id = "0190a0a0-0000-7000-8000-000000000000";
    for (path, item) in doc["paths"].as_object().unwrap() {
        let concrete = path.replace("{id}", id);
        for method in ["GET", "POST", "PUT", "PATCH", "DELETE"] {
            let req =
                axum::http::Request::builder().method(method).uri(&concrete).body(axum::body::Body::empty()).unwrap();
            let res = app.clone().oneshot(req).await.unwrap();
            let status = res.status().as_u16();
            // Large enough for the biggest file the page loads (three.js's core).
            let body = axum::body::to_bytes(res.into_body(), 1 << 24).await.unwrap();
            let listed = item.get(method.to_lowercase()).is_some();
            if listed {
                assert_ne!(status, 405, "{method} {path}");
                let text = String::from_utf8_lossy(&body);
                assert!(!text.contains("no-route"), "{method} {path}: {text}");
            } else {
                assert_eq!(status, 405, "{method} {path} should not be served");
            }
        }
    }
    // The document is served with the server's own limits: the repository's is the default
    // server's, and a server with other caps states those.
    let served = |config: Config| async {
        let app = hemirad::server::app(AppState::new(config).unwrap());
        let req = axum::http::Request::get("/openapi.yaml").body(axum::body::Body::empty()).unwrap();
        let res = app.oneshot(req).await.unwrap();
        assert_eq!(res.status(), 200);
        assert_eq!(res.headers()["content-type"], "application/yaml");
        let body = axum::body::to_bytes(res.into_body(), 1 << 20).await.unwrap();
        serde_norway::from_slice::<Value>(&body).unwrap()
    };
    assert_eq!(served(Config { caps: Config::default().caps, ..test_config() }).await, doc);
    let mut small = test_config();
    small.caps.max_width = 320;
    small.caps.max_elements = 5000;
    let small_doc = served(small).await;
    let input = &small_doc["components"]["schemas"]["SettingsInput"]["properties"];
    assert_eq!((input["width"]["maximum"].as_u64(), input["elements"]["maximum"].as_u64()), (Some(320), Some(5000)));
    assert_eq!(small_doc["components"]["schemas"]["Settings"]["properties"]["width"]["maximum"], 320);
    assert_eq!(input["max_shots"]["maximum"].as_u64(), Some(u64::MAX));
    assert_eq!(
        small_doc["components"]["parameters"]["width"]["schema"]["$ref"],
        "#/components/schemas/SettingsInput/properties/width"
    );
    let mut rest = small_doc.clone();
    for (schema, name) in
        [("SettingsInput", "width"), ("Settings", "width"), ("SettingsInput", "elements"), ("Settings", "elements")]
    {
        rest["components"]["schemas"][schema]["properties"][name]["maximum"] =
            doc["components"]["schemas"][schema]["properties"][name]["maximum"].clone();
    }
    assert_eq!(rest, doc, "only the limits differ");
}

/// The document's example submission is one a generic client can send as it stands (API fuzzers
/// start from it, and follow its links to every operation on the job): it is accepted, converges,
/// and its settings part is the document's own settings schema.
#[test]
fn the_documents_example_submission_is_accepted_and_converges() {
    let doc = openapi();
    let example = &doc["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]["multipart/form-data"]["example"];
    let scene = example["scene"].as_str().expect("the example's scene part");
    conforms("SettingsInput", &example["settings"]);
    let settings = example["settings"].to_string();
    let body = multipart(&[
        ("scene", Some("scene"), "model/gltf+json", scene.as_bytes()),
        ("settings", None, "application/json", settings.as_bytes()),
    ]);
    let s = TestServer::start(test_config());
    let job = submit(&s, "", &multipart_type(), &body);
    conforms("Job", &job);
    let id = job["id"].as_str().unwrap();
    let done = wait_state(&s, id, "converged");
    assert_eq!(done["scene"]["cameras"], 1, "{done}");
    assert_eq!(done["settings"]["elements"], example["settings"]["elements"], "{done}");
}

/// A job's `time_limit` without an element budget plans the mesh at submission: the job's settings
/// carry the choice (so a restarted or remote worker meshes it the same way) and its report says
/// how it was made. A job with no time limit gets the server's as a cut, with the default mesh,
/// and a server whose caps are below the defaults gives its caps instead of refusing.
#[test]
fn a_time_limit_plans_the_mesh_at_submission_and_the_job_keeps_the_choice() {
    let mut config = test_config();
    config.caps.max_elements = 5000;
    config.caps.max_hemicube = 64;
    let s = TestServer::start(config);
    let id = submit_cornell(&s, "time_limit=0.5&width=32&height=24");
    // Converged, or stopped by the limit on a machine slower than the pilot saw.
    let done = wait_for(&s, &id, "finished", |j| j["finished_at"].is_string());
    assert!(["converged", "stopped"].contains(&done["state"].as_str().unwrap()), "{done}");
    let report = get(&s.url(&format!("/v1/jobs/{id}/report.json"))).json();
    conforms("Report", &report);
    let plan = &report["budget"];
    assert_eq!(plan["time_limit"], 0.5, "{report}");
    assert_eq!(done["settings"]["elements"], plan["elements"], "{done}");
    assert_eq!(done["settings"]["hemicube"], plan["hemicube"], "{done}");
    assert!(plan["elements"].as_u64().unwrap() <= 5000 && plan["hemicube"].as_u64().unwrap() <= 64, "{plan}");
    // Without a time limit: the default mesh at the server's caps, and the server's limit as a cut.
    let other = submit(&s, "width=32&height=24&max_shots=50", "model/gltf+json", hemirad::DEFAULT_SCENE);
    assert_eq!(
        (other["settings"]["elements"].as_u64(), other["settings"]["hemicube"].as_u64()),
        (Some(5000), Some(64))
    );
    let id = other["id"].as_str().unwrap();
    wait_state(&s, id, "stopped");
    assert!(get(&s.url(&format!("/v1/jobs/{id}/report.json"))).json()["budget"].is_null());
}

/// A side the limits allow is never refused for the side the client left out: that one follows
/// the picture's aspect up to the image limit (a job on a 4:3 camera given only its height, an
/// image of a 1:4 job given only its width), and an explicit side past the limit still is.
#[test]
fn a_missing_image_side_stops_at_the_image_limit() {
    let mut config = test_config();
    config.caps.max_width = 64;
    config.caps.max_height = 64;
    let s = TestServer::start(config);
    let doc = openapi();
    let example = &doc["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]["multipart/form-data"]["example"];
    let scene = example["scene"].as_str().expect("the example's scene part");
    let job = submit(&s, "height=64&elements=200&hemicube=16", "model/gltf+json", scene.as_bytes());
    let id = job["id"].as_str().unwrap();
    let done = wait_state(&s, id, "converged");
    assert_eq!((done["scene"]["width"].as_u64(), done["scene"]["height"].as_u64()), (Some(64), Some(64)), "{done}");

    let tall = submit_cornell(&s, "width=16&height=64&elements=200&hemicube=16");
    wait_state(&s, &tall, "converged");
    let png = get(&s.url(&format!("/v1/jobs/{tall}/image.png?width=64")));
    assert_eq!(png.status, 200, "{}", String::from_utf8_lossy(&png.body));
    assert_eq!(decode_png(&png.body).dimensions(), (64, 64));
    let png = get(&s.url(&format!("/v1/jobs/{tall}/image.png?height=32")));
    assert_eq!(decode_png(&png.body).dimensions(), (8, 32), "the aspect is kept within the limit");
    get(&s.url(&format!("/v1/jobs/{tall}/image.png?width=65"))).problem(422, "unprocessable");
}

#[test]
fn the_validator_catches_what_the_schemas_forbid() {
    // So that `conforms` passing means something.
    let doc = openapi();
    let s = &doc["components"]["schemas"]["Progress"];
    let good = json!({"shots": 1, "unshot_fraction": 0.5, "elapsed_seconds": 0.1, "elements": 2, "snapshot": 1});
    assert!(check(&doc, s, &good, "p").is_ok());
    let mut extra = good.clone();
    extra["surprise"] = json!(1);
    assert!(check(&doc, s, &extra, "p").is_err());
    let mut wrong = good.clone();
    wrong["shots"] = json!("many");
    assert!(check(&doc, s, &wrong, "p").is_err());
    let missing = json!({"shots": 1});
    assert!(check(&doc, s, &missing, "p").is_err());
    let job = &doc["components"]["schemas"]["State"];
    assert!(check(&doc, job, &json!("exploded"), "s").is_err());
    let hemicube = &doc["components"]["schemas"]["SettingsInput"]["properties"]["hemicube"];
    assert!(check(&doc, hemicube, &json!(64), "h").is_ok());
    assert!(check(&doc, hemicube, &json!(63), "h").is_err(), "the hemicube's side faces are half a face high");
}
