//! `--data-dir`: nothing accepted is lost when the server dies. The server runs as a child process
//! and is killed for real (SIGKILL mid-solve), or stopped with SIGTERM, and started again on the
//! same folder; damaged folders are made by hand.

use super::server::*;
use super::server_process::ChildServer;
use hemirad::server::config::Config;
use serde_json::Value;
use std::path::Path;
use std::time::{Duration, Instant};

/// A job that solves for most of a second: long enough to be caught mid-solve, short enough to
/// run to convergence again after the restart.
const MEDIUM: &str = "elements=4000&hemicube=64&threshold=0.002&width=32&height=24";

fn args(dir: &Path) -> Vec<String> {
    ["--data-dir", dir.to_str().unwrap(), "--workers", "1", "--queue", "4", "--snapshot-interval", "20ms"]
        .map(str::to_owned)
        .to_vec()
}

fn start(dir: &Path) -> ChildServer {
    let a = args(dir);
    ChildServer::start(&a.iter().map(String::as_str).collect::<Vec<_>>())
}

/// Job folders under the data directory.
fn job_dirs(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir.join("jobs"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Everything a client can fetch of a finished job.
struct Fetched {
    job: Value,
    png: Answer,
    exr: Answer,
    report: Answer,
}

fn fetch(s: &impl Service, id: &str) -> Fetched {
    let f = Fetched {
        job: job(s, id),
        png: get(&s.url(&format!("/v1/jobs/{id}/image.png"))),
        exr: get(&s.url(&format!("/v1/jobs/{id}/image.exr"))),
        report: get(&s.url(&format!("/v1/jobs/{id}/report.json"))),
    };
    for a in [&f.png, &f.exr, &f.report] {
        assert_eq!(a.status, 200, "{}", String::from_utf8_lossy(&a.body));
    }
    f
}

fn submit_keyed(s: &impl Service, key: &str) -> Answer {
    answer(
        client()
            .post(&s.url(&format!("/v1/jobs?{SMALL}")))
            .header("Content-Type", "model/gltf+json")
            .header("Idempotency-Key", key)
            .send(hemirad::DEFAULT_SCENE),
    )
}

#[test]
fn a_killed_server_restarts_with_its_jobs_and_results() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let mut s = start(dir);
    let done = submit_cornell(&s, SMALL);
    let keyed = submit_keyed(&s, "restart-key");
    assert_eq!(keyed.status, 202);
    let keyed = keyed.json()["id"].as_str().unwrap().to_owned();
    wait_state(&s, &done, "converged");
    wait_state(&s, &keyed, "converged");
    let before = fetch(&s, &done);
    let interrupted = submit_cornell(&s, MEDIUM);
    let queued = submit_cornell(&s, SMALL);
    wait_for(&s, &interrupted, "solving", |j| j["state"] == "running" && j["progress"]["shots"].as_u64() > Some(0));
    assert_eq!(job(&s, &queued)["state"], "queued");
    let t = Instant::now();
    s.kill();
    eprintln!("SIGKILL with job {interrupted} mid-solve and {queued} queued");
    // Accepted jobs are on disk; only finished ones have results.
    assert_eq!(job_dirs(dir).len(), 4);
    for (id, finished) in [(&done, true), (&interrupted, false), (&queued, false)] {
        let d = dir.join("jobs").join(id);
        assert!(d.join("upload.bin").is_file() && d.join("job.json").is_file(), "{id}");
        assert_eq!(d.join("image.png").is_file(), finished, "{id}");
    }

    let s = start(dir);
    eprintln!("restarted and listening {:.0} ms after the kill", t.elapsed().as_secs_f64() * 1e3);
    let listed: Vec<String> = get(&s.url("/v1/jobs")).json()["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["id"].as_str().unwrap().to_owned())
        .collect();
    for id in [&done, &keyed, &interrupted, &queued] {
        assert!(listed.contains(id), "{id} is not listed after the restart: {listed:?}");
    }
    // The finished job is as it was, and its results are the same bytes with the same validators.
    let after = fetch(&s, &done);
    assert_eq!(after.job, before.job, "the job reads the same");
    conforms("Job", &after.job);
    for (a, b, what) in
        [(&after.png, &before.png, "PNG"), (&after.exr, &before.exr, "EXR"), (&after.report, &before.report, "report")]
    {
        assert!(a.body == b.body, "the {what} changed across the restart");
        assert_eq!(a.header("etag"), b.header("etag"), "{what}");
    }
    let tag = before.png.header("etag").unwrap();
    assert_eq!(get_with(&s.url(&format!("/v1/jobs/{done}/image.png")), "If-None-Match", &tag).status, 304);
    // Another view of it is rendered from the kept scene and snapshot, without solving.
    let small = get(&s.url(&format!("/v1/jobs/{done}/image.png?width=32")));
    assert_eq!(small.status, 200, "{}", String::from_utf8_lossy(&small.body));
    assert_eq!(decode_png(&small.body).dimensions(), (32, 24));
    // The idempotency key still names its job.
    let replay = submit_keyed(&s, "restart-key");
    assert_eq!((replay.status, replay.json()["id"].as_str()), (202, Some(keyed.as_str())));
    assert_eq!(replay.header("idempotent-replayed").as_deref(), Some("true"));

    // The interrupted and the queued job start over and converge, in their submission order.
    let j = wait_for(&s, &interrupted, "finished", |j| j["finished_at"].is_string());
    assert_eq!((j["state"].as_str(), j["stop_reason"].as_str()), (Some("converged"), Some("converged")), "{j}");
    conforms("Job", &j);
    let q = wait_state(&s, &queued, "converged");
    assert!(q["started_at"].as_str() >= j["started_at"].as_str(), "FIFO after the restart");
    assert!(s.log().contains("queued again after a restart"), "{}", s.log());
    // Started over from its scene, the job gives the CLI's image exactly (solves are deterministic).
    let out = tempfile::tempdir().unwrap();
    let exr_path = out.path().join("m.exr");
    let cli = std::process::Command::new(env!("CARGO_BIN_EXE_hemirad"))
        .args(["render", "-q", "--elements", "4000", "--hemicube", "64", "--threshold", "0.002"])
        .args(["--width", "32", "--height", "24", "-o"])
        .arg(&exr_path)
        .output()
        .unwrap();
    assert!(cli.status.success(), "{}", String::from_utf8_lossy(&cli.stderr));
    let served = exr_pixels(&get(&s.url(&format!("/v1/jobs/{interrupted}/image.exr"))).body);
    assert!(served.pixels == exr_pixels(&std::fs::read(&exr_path).unwrap()).pixels, "differs from the CLI");
    let m = String::from_utf8(get(&s.url("/metrics")).body).unwrap();
    assert!(m.contains("hemirad_jobs_requeued_total 2"), "{m}");
}

#[test]
fn sigterm_leaves_running_jobs_to_the_next_start() {
    let tmp = tempfile::tempdir().unwrap();
    let mut s = start(tmp.path());
    let id = submit_cornell(&s, LONG);
    wait_state(&s, &id, "running");
    let status = s.terminate();
    assert!(status.success(), "{status}: {}", s.log());
    // Shutdown cancelled the solve in memory only; on disk the job is still unfinished.
    let s = start(tmp.path());
    let j = job(&s, &id);
    assert!(j["state"] == "queued" || j["state"] == "running", "{j}");
    assert!(j["reason"].is_null(), "{j}");
    assert_eq!(post_empty(&s.url(&format!("/v1/jobs/{id}/cancel"))).status, 202);
    assert_eq!(wait_state(&s, &id, "cancelled")["reason"], "cancelled by request");
}

fn durable_config(dir: &Path) -> Config {
    Config { data_dir: Some(dir.to_path_buf()), ..test_config() }
}

#[test]
fn damaged_files_are_set_aside_and_never_block_startup() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (a, b, png) = {
        let mut s = TestServer::start(durable_config(dir));
        let (a, b) = (submit_cornell(&s, SMALL), submit_cornell(&s, SMALL));
        wait_state(&s, &a, "converged");
        wait_state(&s, &b, "converged");
        let png = get(&s.url(&format!("/v1/jobs/{a}/image.png"))).body;
        s.shut_down();
        (a, b, png)
    };
    let jobs = dir.join("jobs");
    // A record cut short, as by a crash mid-write on a file system without atomic rename.
    let rec = jobs.join(&b).join("job.json");
    let text = std::fs::read(&rec).unwrap();
    std::fs::write(&rec, &text[..text.len() / 2]).unwrap();
    // Temporary files of interrupted writes, a submission that never got its record, a stray file.
    std::fs::write(jobs.join(&a).join(".job.json.999-1.tmp"), b"{\"half\":").unwrap();
    std::fs::write(dir.join(".hemirad-data.json.999-2.tmp"), b"").unwrap();
    let orphan = jobs.join("0190a0a0-0000-7000-8000-000000000001");
    std::fs::create_dir(&orphan).unwrap();
    std::fs::write(orphan.join("upload.bin"), b"HMRDUPL1").unwrap();
    std::fs::write(jobs.join("notes.txt"), b"not a job").unwrap();
    // A stored result damaged: the view is made again from the kept scene and snapshot.
    let img = jobs.join(&a).join("image.png");
    std::fs::write(&img, &std::fs::read(&img).unwrap()[..100]).unwrap();

    let s = TestServer::start(durable_config(dir));
    let listed = get(&s.url("/v1/jobs")).json();
    let ids: Vec<&str> = listed["jobs"].as_array().unwrap().iter().map(|j| j["id"].as_str().unwrap()).collect();
    assert_eq!(ids, [a.as_str()], "only the sound job is back");
    assert!(get(&s.url(&format!("/v1/jobs/{a}/image.png"))).body == png, "rebuilt byte for byte");
    let mut set_aside: Vec<String> = std::fs::read_dir(dir.join("quarantine"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    set_aside.sort();
    let mut expected = vec![b.clone(), "0190a0a0-0000-7000-8000-000000000001".to_owned(), "notes.txt".to_owned()];
    expected.sort();
    assert_eq!(set_aside, expected);
    assert!(!jobs.join(&a).join(".job.json.999-1.tmp").exists() && !dir.join(".hemirad-data.json.999-2.tmp").exists());
    // New jobs go on as usual.
    let c = submit_cornell(&s, SMALL);
    wait_state(&s, &c, "converged");
}

#[test]
fn eviction_and_expiry_delete_the_files_too() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let config = Config { workers: 1, queue: 1, max_jobs: 2, retention: Duration::from_secs(2), ..durable_config(dir) };
    let mut s = TestServer::start(config.clone());
    let mut ids = Vec::new();
    for _ in 0..3 {
        let id = submit_cornell(&s, SMALL);
        wait_state(&s, &id, "converged");
        ids.push(id);
    }
    // The third job evicted the first, files and all.
    let mut kept = ids[1..].to_vec();
    kept.sort();
    assert_eq!(job_dirs(dir), kept);
    let finished = Instant::now();
    s.shut_down();
    drop(s);
    // Restarted after their retention ran out, the jobs are gone at once.
    std::thread::sleep(Duration::from_secs(2).saturating_sub(finished.elapsed()) + Duration::from_millis(100));
    let s = TestServer::start(config);
    assert_eq!(get(&s.url("/v1/jobs")).json()["jobs"].as_array().unwrap().len(), 0);
    assert!(job_dirs(dir).is_empty());
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

fn fixtures() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

#[test]
fn a_format_1_data_dir_is_migrated_with_its_jobs_results_and_keys() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("data");
    let old = fixtures().join("data-dir-format-1");
    copy_dir(&old, &dir);
    let served: Value =
        serde_json::from_slice(&std::fs::read(fixtures().join("data-dir-format-1.served.json")).unwrap()).unwrap();
    let done = served["job"]["id"].as_str().unwrap().to_owned();
    let s = TestServer::start(durable_config(&dir));

    // The finished job reads as the old server served it, and its results are the same bytes.
    let a = get(&s.url(&format!("/v1/jobs/{done}")));
    let (mut job, mut old_job) = (a.json(), served["job"].clone());
    // The job now shows every setting in force; the ones format 1 kept have the values it had.
    let (settings, old_settings) = (job["settings"].take(), old_job["settings"].take());
    // Formats added since (the baked glTF) are offered for old jobs too, made from the kept scene.
    let glb = job["links"].as_object_mut().unwrap().remove("scene_glb");
    assert_eq!(glb.as_ref().and_then(Value::as_str), Some(format!("/v1/jobs/{done}/scene.glb").as_str()));
    assert_eq!(job, old_job);
    for (name, value) in old_settings.as_object().unwrap() {
        assert_eq!(&settings[name], value, "setting {name}");
    }
    assert_eq!(a.header("etag").as_deref(), served["job_etag"].as_str());
    let png = get(&s.url(&format!("/v1/jobs/{done}/image.png")));
    assert_eq!(png.header("etag").as_deref(), served["png_etag"].as_str());
    for (file, answer) in [
        ("image.png", png),
        ("image.exr", get(&s.url(&format!("/v1/jobs/{done}/image.exr")))),
        ("report.json", get(&s.url(&format!("/v1/jobs/{done}/report.json")))),
    ] {
        assert_eq!(answer.status, 200, "{file}");
        assert!(answer.body == std::fs::read(old.join("jobs").join(&done).join(file)).unwrap(), "{file} changed");
    }
    // Another view is made from the migrated scene and snapshot.
    let small = get(&s.url(&format!("/v1/jobs/{done}/image.png?width=8")));
    assert_eq!((small.status, decode_png(&small.body).dimensions()), (200, (8, 6)));
    // The key still names its job.
    let replay = answer(
        client()
            .post(&s.url("/v1/jobs?elements=100&hemicube=16&width=16&height=12&supersample=1"))
            .header("Content-Type", "model/gltf+json")
            .header("Idempotency-Key", "fixture-key")
            .send(hemirad::DEFAULT_SCENE),
    );
    assert_eq!((replay.status, replay.json()["id"].as_str()), (202, Some(done.as_str())));
    // The queued multipart job runs from its migrated submission.
    let queued: Vec<String> = job_dirs(&dir).into_iter().filter(|d| *d != done).collect();
    assert_eq!(queued.len(), 1);
    let j = wait_state(&s, &queued[0], "converged");
    assert_eq!(j["scene"]["file"], "cornell.gltf");
    // Everything on disk is the new format.
    let marker: Value = serde_json::from_slice(&std::fs::read(dir.join("hemirad-data.json")).unwrap()).unwrap();
    assert_eq!(marker["format"], 2);
    for id in job_dirs(&dir) {
        let upload = std::fs::read(dir.join("jobs").join(&id).join("upload.bin")).unwrap();
        assert!(upload.starts_with(b"HMRDUPL2"), "{id}");
    }
}

#[test]
fn a_deleted_job_stays_deleted_even_if_its_files_went_only_part_way() {
    let tmp = tempfile::tempdir().unwrap();
    let config = durable_config(tmp.path());
    let crash = config.faults.crash_mid_delete.clone();
    let id = {
        let mut s = TestServer::start(config.clone());
        let id = submit_cornell(&s, SMALL);
        wait_state(&s, &id, "converged");
        // The deletion stops after one file, as a crash part way through would leave it.
        crash.store(true, std::sync::atomic::Ordering::SeqCst);
        assert_eq!(delete(&s.url(&format!("/v1/jobs/{id}"))).status, 204);
        s.shut_down();
        id
    };
    let s = TestServer::start(Config { faults: Default::default(), ..config });
    get(&s.url(&format!("/v1/jobs/{id}"))).problem(404, "no-such-job");
    assert!(job_dirs(tmp.path()).is_empty());
    assert_eq!(std::fs::read_dir(tmp.path().join("quarantine")).unwrap().count(), 0, "nothing set aside");
}

#[test]
fn job_validators_and_event_ids_never_repeat_across_a_crash() {
    let tmp = tempfile::tempdir().unwrap();
    let mut s = start(tmp.path());
    let id = submit_cornell(&s, MEDIUM);
    // Every version seen before the crash, by validator.
    let mut before = std::collections::HashMap::new();
    let t = Instant::now();
    loop {
        let a = get(&s.url(&format!("/v1/jobs/{id}")));
        let j = a.json();
        before.insert(a.header("etag").unwrap(), j["progress"]["shots"].clone());
        if j["progress"]["shots"].as_u64() > Some(0) && before.len() > 5 {
            break;
        }
        assert!(t.elapsed() < PATIENCE, "never running: {j}");
    }
    s.kill();
    let s = start(tmp.path());
    let tags: Vec<String> = before.keys().cloned().collect();
    let events = read_events(&s.url(&format!("/v1/jobs/{id}/events")));
    let j = job(&s, &id);
    assert_eq!(j["state"], "converged");
    // An If-None-Match of any earlier version never answers 304 for the new one.
    let a = get_with(&s.url(&format!("/v1/jobs/{id}")), "If-None-Match", &tags.join(", "));
    assert_eq!(a.status, 200);
    assert!(!tags.contains(&a.header("etag").unwrap()));
    let revision = |tag: &str| tag.trim_matches('"').rsplit_once("-r").unwrap().1.parse::<u64>().unwrap();
    let newest_before = tags.iter().map(|t| revision(t)).max().unwrap();
    for e in &events {
        assert!(e.id.parse::<u64>().unwrap() > newest_before, "event id {} was used before the crash", e.id);
    }
}

/// A value other than its default for every job setting, as `name=value` (a flag without a
/// value for the CLI's booleans). The test below refuses a setting missing from this list, so a
/// new one is covered as soon as it is declared.
const EVERY_SETTING: [(&str, &str); 23] = [
    ("width", "40"),
    ("height", "30"),
    ("elements", "3000"),
    ("patch_elements", "8"),
    ("hemicube", "96"),
    ("threshold", "0.003"),
    ("max_shots", "100000"),
    ("time_limit", "500"),
    ("camera", "0"),
    ("supersample", "3"),
    ("exposure", "-0.5"),
    ("tonemap", "reinhard"),
    ("bake", "irradiance"),
    ("seed", "7"),
    ("fixed_hemicube", "true"),
    ("overshoot", "1.3"),
    ("adaptive", "true"),
    ("form_factors", "raycast"),
    ("weak_shot", "0.002"),
    ("strong_shot", "0.02"),
    ("sky", "overcast:0.5"),
    ("ground", "0.3"),
    ("meshing", "1"),
];

/// A job kept by a server from before meshing versions were recorded names none in its settings;
/// it was meshed by version 1 (no shadow lines), and a later server rebuilds that mesh to render a
/// new view of it. Simulated: a sun-lit job meshed by version 1, its record then stripped of the
/// version, as an older server wrote it.
#[test]
fn a_kept_job_that_names_no_meshing_version_is_rebuilt_to_version_1() {
    let scene = std::fs::read(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/outdoor.gltf")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let mut s = start(dir);
    let id = submit(&s, "elements=1500&hemicube=32&width=16&height=16&meshing=1", "model/gltf+json", &scene)["id"]
        .as_str()
        .unwrap()
        .to_owned();
    let j = wait_state(&s, &id, "converged");
    assert_eq!(j["settings"]["meshing"], 1);
    s.kill();
    let record = dir.join("jobs").join(&id).join("job.json");
    let mut kept: Value = serde_json::from_slice(&std::fs::read(&record).unwrap()).unwrap();
    assert!(kept["settings"].as_object_mut().unwrap().remove("meshing").is_some(), "the record names the version");
    std::fs::write(&record, serde_json::to_vec(&kept).unwrap()).unwrap();
    let s = start(dir);
    assert_eq!(job(&s, &id)["settings"]["meshing"], Value::Null);
    let view = get(&s.url(&format!("/v1/jobs/{id}/image.png?width=8")));
    assert_eq!(view.status, 200, "{}", String::from_utf8_lossy(&view.body));
}

#[test]
fn every_setting_survives_a_kill_and_gives_the_cli_s_bytes() {
    // The list names every declared setting, each with a value that is not its default.
    let defaults = serde_json::to_value(hemirad::settings::Settings::default()).unwrap();
    let declared: std::collections::BTreeSet<&str> = defaults.as_object().unwrap().keys().map(String::as_str).collect();
    let listed: std::collections::BTreeSet<&str> = EVERY_SETTING.iter().map(|(k, _)| *k).collect();
    assert_eq!(listed, declared, "EVERY_SETTING must list every setting");
    let given = hemirad::settings::Settings::from_pairs(EVERY_SETTING.iter().map(|&(k, v)| (k, v.to_owned()))).unwrap();
    let given = serde_json::to_value(given).unwrap();
    for (k, _) in EVERY_SETTING {
        assert_ne!(given[k], defaults[k], "{k} is given its default");
    }

    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let mut s = start(dir);
    let query: Vec<String> = EVERY_SETTING.iter().map(|(k, v)| format!("{k}={v}")).collect();
    let id = submit_cornell(&s, &query.join("&"));
    wait_for(&s, &id, "solving", |j| j["state"] == "running" && j["progress"]["shots"].as_u64() > Some(0));
    s.kill();
    let s = start(dir);
    let j = wait_state(&s, &id, "converged");
    assert!(s.log().contains("queued again after a restart"), "the job was not caught mid-solve: {}", s.log());
    assert_eq!(j["settings"], given, "the job's settings read back as given");

    let out = tempfile::tempdir().unwrap();
    let (png, exr, report) = (out.path().join("m.png"), out.path().join("m.exr"), out.path().join("m.json"));
    let glb = out.path().join("m.glb");
    let mut cli = std::process::Command::new(env!("CARGO_BIN_EXE_hemirad"));
    cli.args(["render", "-q"]);
    for (k, v) in EVERY_SETTING {
        let flag = format!("--{}", k.replace('_', "-"));
        match v {
            "true" => cli.arg(flag),
            _ => cli.arg(flag).arg(v),
        };
    }
    let run =
        cli.arg("-o").arg(&png).arg("-o").arg(&exr).arg("-o").arg(&glb).arg("--report").arg(&report).output().unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let served_png = get(&s.url(&format!("/v1/jobs/{id}/image.png")));
    assert!(served_png.body == std::fs::read(&png).unwrap(), "the PNG differs from the CLI's");
    let served_exr = exr_pixels(&get(&s.url(&format!("/v1/jobs/{id}/image.exr"))).body);
    assert!(served_exr.pixels == exr_pixels(&std::fs::read(&exr).unwrap()).pixels, "the EXR differs from the CLI's");
    let served_glb = get(&s.url(&format!("/v1/jobs/{id}/scene.glb")));
    assert!(served_glb.body == std::fs::read(&glb).unwrap(), "the baked glTF differs from the CLI's");
    let served: Value = get(&s.url(&format!("/v1/jobs/{id}/report.json"))).json();
    let cli_report: Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    for k in ["settings", "elements", "shots", "stop_reason", "energy", "surfaces"] {
        assert_eq!(served[k], cli_report[k], "the report's {k} differs from the CLI's");
    }
}
