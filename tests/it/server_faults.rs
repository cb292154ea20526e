//! Resource faults: a solve that panics, a disk that fills up, a data directory that cannot be
//! used, and clients that hang up halfway. Each time the server says what happened and carries on.

use super::server::*;
use super::server_process::ChildServer;
use hemirad::server::config::Config;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

#[test]
fn a_panicking_solve_fails_its_job_and_the_server_carries_on() {
    let config = test_config();
    let fault = config.faults.panic_next_solve.clone();
    let s = TestServer::start(config);
    fault.store(true, Ordering::SeqCst);
    let id = submit_cornell(&s, SMALL);
    let j = wait_for(&s, &id, "finished", |j| j["finished_at"].is_string());
    assert_eq!(j["state"], "failed", "{j}");
    assert!(j["reason"].as_str().unwrap().contains("internal error"), "{j}");
    assert!(j["stop_reason"].is_null());
    conforms("Job", &j);
    // What it had published before the panic (the emission-only state) stays viewable.
    assert_eq!(get(&s.url(&format!("/v1/jobs/{id}/image.png"))).status, 200);
    let m = String::from_utf8(get(&s.url("/metrics")).body).unwrap();
    assert!(m.contains("hemirad_jobs_finished_total{state=\"failed\"} 1"), "{m}");
    // The worker it ran on is free again and the next job is unaffected.
    let next = submit_cornell(&s, SMALL);
    wait_state(&s, &next, "converged");
    assert_eq!(get(&s.url("/readyz")).status, 200);
}

#[test]
fn a_full_disk_refuses_new_jobs_and_degrades_readiness_until_it_clears() {
    let tmp = tempfile::tempdir().unwrap();
    let config = Config { data_dir: Some(tmp.path().to_path_buf()), ..test_config() };
    let disk_full = config.faults.disk_full.clone();
    let mut s = TestServer::start(config.clone());
    let kept = submit_cornell(&s, SMALL);
    wait_state(&s, &kept, "converged");
    let running = submit_cornell(&s, "elements=4000&hemicube=64&threshold=0.002&width=32&height=24");
    wait_state(&s, &running, "running");
    disk_full.store(true, Ordering::SeqCst);

    // A submission that cannot be written is refused, and says to come back.
    let a = post(&s.url(&format!("/v1/jobs?{SMALL}")), "model/gltf+json", hemirad::DEFAULT_SCENE);
    let p = a.problem(503, "storage-unavailable");
    conforms("Problem", &p);
    assert!(a.header("retry-after").is_some());
    assert!(!p["detail"].as_str().unwrap().contains(tmp.path().to_str().unwrap()), "no server paths: {p}");
    // The job that was running finishes; its results cannot be kept, so they stay in memory.
    let j = wait_for(&s, &running, "finished", |j| j["finished_at"].is_string());
    assert_eq!(j["state"], "converged", "{j}");
    assert_eq!(get(&s.url(&format!("/v1/jobs/{running}/image.png"))).status, 200);
    assert_eq!(get(&s.url(&format!("/v1/jobs/{kept}/image.exr"))).status, 200, "stored results still serve");
    get(&s.url("/readyz")).problem(503, "storage-unavailable");
    let m = String::from_utf8(get(&s.url("/metrics")).body).unwrap();
    assert!(m.lines().any(|l| l.starts_with("hemirad_storage_errors_total ") && !l.ends_with(" 0")), "{m}");

    // Space again: readiness comes back by itself (a probe write), and so do submissions.
    disk_full.store(false, Ordering::SeqCst);
    let t = Instant::now();
    while get(&s.url("/readyz")).status != 200 {
        assert!(t.elapsed() < PATIENCE, "never ready again");
        std::thread::sleep(Duration::from_millis(100));
    }
    eprintln!("ready again {:.0} ms after the disk had room", t.elapsed().as_secs_f64() * 1e3);
    let after = submit_cornell(&s, SMALL);
    wait_state(&s, &after, "converged");
    s.shut_down();
    drop(s);

    // On disk, the job whose results were lost never finished: the next start runs it again.
    let s = TestServer::start(Config { faults: Default::default(), ..config });
    let j = wait_for(&s, &running, "finished again", |j| j["finished_at"].is_string());
    assert_eq!(j["state"], "converged", "{j}");
    for id in [&kept, &after] {
        assert_eq!(job(&s, id)["state"], "converged");
    }
}

#[test]
fn an_unusable_data_dir_stops_startup_with_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let newer = tmp.path().join("newer");
    std::fs::create_dir(&newer).unwrap();
    std::fs::write(newer.join("hemirad-data.json"), b"{\"format\": 99}").unwrap();
    for (dir, needle) in [
        (file.clone(), "cannot create the data directory"),
        (file.join("sub"), "cannot create the data directory"),
        (newer.clone(), "format 99"),
    ] {
        let t = Instant::now();
        let Err((status, log)) = ChildServer::try_start(&["--data-dir", dir.to_str().unwrap()]) else {
            panic!("the server started on {}", dir.display());
        };
        assert!(status.contains("exit status: 1"), "{status}");
        assert!(log.contains("error: data directory:") && log.contains(needle), "{}: {log}", dir.display());
        assert!(log.contains(&dir.display().to_string()), "the error names the folder: {log}");
        assert!(t.elapsed() < Duration::from_secs(10));
    }
}

/// Reads from a raw connection until `n` bytes came or it closed.
fn read_some(c: &mut TcpStream, n: usize) -> Vec<u8> {
    c.set_read_timeout(Some(PATIENCE)).unwrap();
    let mut buf = vec![0u8; n];
    let mut got = 0;
    while got < n {
        match c.read(&mut buf[got..]) {
            Ok(0) | Err(_) => break,
            Ok(k) => got += k,
        }
    }
    buf.truncate(got);
    buf
}

#[test]
fn clients_that_hang_up_leak_no_permits_tasks_or_streams() {
    let config = Config { workers: 1, queue: 3, ..test_config() };
    let s = TestServer::start(config);
    // A job that keeps publishing snapshots while clients come and go.
    let busy = submit_cornell(&s, LONG);
    wait_for(&s, &busy, "running with a snapshot", |j| j["progress"]["snapshot"].as_u64() > Some(1));
    std::thread::sleep(Duration::from_millis(200));
    let (tasks, imports) = (s.alive_tasks(), s.state.imports.available_permits());

    // Uploads cut off halfway: the headers promise 4 MiB, 1 MiB comes, the socket closes.
    for kind in ["model/gltf-binary", "multipart/form-data; boundary=x"] {
        for _ in 0..10 {
            let mut c = TcpStream::connect(s.addr).unwrap();
            let head = format!(
                "POST /v1/jobs?{SMALL} HTTP/1.1\r\nHost: t\r\nContent-Type: {kind}\r\nContent-Length: {}\r\n\r\n",
                4 << 20
            );
            c.write_all(head.as_bytes()).unwrap();
            let _ = c.write_all(b"--x\r\nContent-Disposition: form-data; name=\"scene\"\r\n\r\n");
            let _ = c.write_all(&vec![b'{'; 1 << 20]);
        }
    }
    // Downloads abandoned after their first bytes: large re-renders, and event streams.
    for path in [format!("/v1/jobs/{busy}/image.png?width=1024"), format!("/v1/jobs/{busy}/events")] {
        for _ in 0..5 {
            let mut c = TcpStream::connect(s.addr).unwrap();
            c.write_all(format!("GET {path} HTTP/1.1\r\nHost: t\r\n\r\n").as_bytes()).unwrap();
            let head = read_some(&mut c, 64);
            assert!(head.starts_with(b"HTTP/1.1 200"), "{}", String::from_utf8_lossy(&head));
        }
    }

    // Everything they held comes back: tasks, import permits, event-stream gauges.
    let t = Instant::now();
    loop {
        let m = String::from_utf8(get(&s.url("/metrics")).body).unwrap();
        let sse_open = !m.contains("hemirad_sse_clients 0");
        let now = (s.alive_tasks(), s.state.imports.available_permits());
        if now.0 <= tasks && now.1 == imports && !sse_open {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "still held: tasks {now:?} vs {tasks}/{imports}, sse open {sse_open}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    eprintln!("back to {tasks} tasks and {imports} import permits in {:.0} ms", t.elapsed().as_secs_f64() * 1e3);
    // And the queue takes its full worth of jobs: 1 running + 3 queued, then 503.
    let mut ids = vec![busy];
    for _ in 0..3 {
        ids.push(submit_cornell(&s, LONG));
    }
    post(&s.url(&format!("/v1/jobs?{SMALL}")), "model/gltf+json", hemirad::DEFAULT_SCENE).problem(503, "queue-full");
    for id in &ids {
        post_empty(&s.url(&format!("/v1/jobs/{id}/cancel")));
    }
    for id in &ids {
        wait_state(&s, id, "cancelled");
    }
}

/// Sends a request's head (and `body`, maybe only part of what it declares); leaves it open.
fn send_head(s: &TestServer, content_length: usize, body: &[u8]) -> TcpStream {
    let mut c = TcpStream::connect(s.addr).unwrap();
    let head = format!(
        "POST /v1/jobs?{SMALL} HTTP/1.1\r\nHost: t\r\nContent-Type: model/gltf+json\r\nContent-Length: {content_length}\r\n\r\n"
    );
    c.write_all(head.as_bytes()).unwrap();
    c.write_all(body).unwrap();
    c
}

/// The status line and body of an answer on a raw connection.
fn answer_on(c: &mut TcpStream) -> String {
    String::from_utf8_lossy(&read_some(c, 4096)).into_owned()
}

#[test]
fn a_full_queue_refuses_an_upload_before_reading_its_body() {
    let config = Config { workers: 1, queue: 1, request_timeout: Duration::from_secs(30), ..test_config() };
    let s = TestServer::start(config);
    let ids = [submit_cornell(&s, LONG), submit_cornell(&s, LONG)];
    // Only the head of a 1 MiB upload: the answer comes without the body ever being sent.
    let mut c = send_head(&s, 1 << 20, b"");
    let text = answer_on(&mut c);
    assert!(text.starts_with("HTTP/1.1 503"), "{text}");
    assert!(text.contains("queue-full") && text.to_ascii_lowercase().contains("retry-after:"), "{text}");
    for id in &ids {
        post_empty(&s.url(&format!("/v1/jobs/{id}/cancel")));
    }
}

#[test]
fn uploads_in_flight_are_bounded_by_count_and_by_bytes() {
    let config = Config {
        max_uploads: 2,
        max_body_bytes: 256 << 10,
        upload_budget_bytes: 300 << 10,
        request_timeout: Duration::from_secs(30),
        ..test_config()
    };
    let s = TestServer::start(config);
    // One upload that declares 200 KiB and sends a little of it: most of the byte budget is taken.
    let slow = send_head(&s, 200 << 10, b"{");
    let admitted = |n: usize| {
        let t = Instant::now();
        while s.state.uploads.available() != 2 - n {
            assert!(t.elapsed() < PATIENCE, "the upload was never admitted");
            std::thread::sleep(Duration::from_millis(5));
        }
    };
    admitted(1);
    let busy = |declared: usize| {
        let mut c = send_head(&s, declared, b"");
        let text = answer_on(&mut c);
        assert!(text.starts_with("HTTP/1.1 503") && text.contains("uploads-busy"), "{text}");
        assert!(text.to_ascii_lowercase().contains("retry-after:"), "{text}");
    };
    // 200 + 150 KiB is over the budget of 300.
    busy(150 << 10);
    // A small one fits in the bytes, and then the count (2) is full.
    let small = send_head(&s, 10 << 10, b"{");
    admitted(2);
    busy(1);
    // Once the slow uploads go, submissions are taken again.
    drop((slow, small));
    let t = Instant::now();
    loop {
        let a = post(&s.url(&format!("/v1/jobs?{SMALL}")), "model/gltf+json", hemirad::DEFAULT_SCENE);
        if a.status == 202 {
            break;
        }
        a.problem(503, "uploads-busy");
        assert!(t.elapsed() < PATIENCE, "the hung-up uploads never gave their budget back");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn restoring_one_jobs_views_holds_up_neither_other_jobs_nor_a_second_rebuild() {
    let tmp = tempfile::tempdir().unwrap();
    let config = Config { data_dir: Some(tmp.path().to_path_buf()), ..test_config() };
    let (a, b) = {
        let mut s = TestServer::start(config.clone());
        let (a, b) = (submit_cornell(&s, SMALL), submit_cornell(&s, SMALL));
        wait_state(&s, &a, "converged");
        wait_state(&s, &b, "converged");
        s.shut_down();
        (a, b)
    };
    let s = TestServer::start(config.clone());
    let faults = &config.faults;
    // Job a's rebuild (another view than the stored one needs the mesh) stalls…
    faults.stall_next_rebuild.store(true, Ordering::SeqCst);
    let url_a = s.url(&format!("/v1/jobs/{a}/image.png?width=32"));
    let first = std::thread::spawn({
        let url = url_a.clone();
        move || get(&url).status
    });
    let t = Instant::now();
    while faults.stall_next_rebuild.load(Ordering::SeqCst) {
        assert!(t.elapsed() < PATIENCE, "the rebuild never started");
        std::thread::sleep(Duration::from_millis(5));
    }
    // …a second request for job a waits for it rather than rebuilding again…
    let second = std::thread::spawn(move || get(&format!("{url_a}&exposure=1")).status);
    // …and job b's views are rebuilt meanwhile.
    assert_eq!(get(&s.url(&format!("/v1/jobs/{b}/image.png?width=32"))).status, 200);
    faults.release_rebuild.notify_one();
    assert_eq!((first.join().unwrap(), second.join().unwrap()), (200, 200));
    let m = String::from_utf8(get(&s.url("/metrics")).body).unwrap();
    assert!(m.contains("hemirad_models_rebuilt_total 2"), "one rebuild per job: {m}");
}

#[test]
fn a_storage_task_that_panics_is_counted_and_the_request_still_answers() {
    let tmp = tempfile::tempdir().unwrap();
    let config = Config { data_dir: Some(tmp.path().to_path_buf()), ..test_config() };
    let s = TestServer::start(config.clone());
    let id = submit_cornell(&s, SMALL);
    wait_state(&s, &id, "converged");
    let stored = get(&s.url(&format!("/v1/jobs/{id}/image.png")));
    // Reading the stored image panics: the image is made again, and the failure is counted.
    config.faults.panic_next_storage_task.store(true, Ordering::SeqCst);
    let again = get(&s.url(&format!("/v1/jobs/{id}/image.png")));
    assert_eq!(again.status, 200);
    assert!(again.body == stored.body, "the same bytes, made again");
    let m = String::from_utf8(get(&s.url("/metrics")).body).unwrap();
    assert!(m.contains("hemirad_storage_errors_total 1"), "{m}");
}
