//! A bounded load test on loopback: clients submitting small jobs as fast as they are taken, while
//! others poll job status and snapshots at 20 Hz each. The only refusals allowed are the
//! documented ones (503 or 429 with `Retry-After`); the queue and the server's memory must stay
//! bounded. It runs against one process, and against an API node with two workers sharing a
//! PostgreSQL database. Short runs are part of the suite; the full ones (200 jobs, 16 submitters)
//! are not:
//!
//! ```sh
//! cargo test --release --test it server_load -- --ignored --nocapture
//! ```

use super::pg::Cluster;
use super::server::{Service, SMALL};
use super::server_process::ChildServer;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

struct Plan {
    jobs: usize,
    submitters: usize,
    pollers: usize,
    /// Requests per second of each poller.
    poll_hz: f64,
    /// Settings of every job.
    query: &'static str,
}

#[derive(Default)]
struct Tally {
    /// Responses by (route, status).
    statuses: Mutex<BTreeMap<(&'static str, u16), u64>>,
    /// Latencies of status and snapshot polls while every worker was busy and jobs waited, seconds.
    status_latency: Mutex<Vec<f64>>,
    snapshot_latency: Mutex<Vec<f64>>,
    /// Transport failures (connection refused or reset): none allowed.
    failures: Mutex<Vec<String>>,
}

impl Tally {
    fn count(&self, route: &'static str, status: u16) {
        *self.statuses.lock().unwrap().entry((route, status)).or_default() += 1;
    }
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// `hemirad_jobs{state="…"} N` from the metrics text.
fn jobs_in(metrics: &str, state: &str) -> u64 {
    let key = format!("hemirad_jobs{{state=\"{state}\"}} ");
    metrics.lines().find_map(|l| l.strip_prefix(&key)?.trim().parse().ok()).unwrap_or(0)
}

struct Outcome {
    wall: Duration,
    tally: Tally,
    max_queued: u64,
    max_active: u64,
    peak_rss_mib: f64,
    accepted: usize,
}

fn run(plan: &Plan, server_args: &[&str]) -> Outcome {
    run_against(plan, &ChildServer::start(server_args))
}

/// An API node on `--database` (solving nothing) and `workers` worker processes.
fn shared(cluster: &Cluster, queue: usize, workers: usize) -> (ChildServer, Vec<ChildServer>) {
    let url = cluster.database();
    let queue = queue.to_string();
    let api = ChildServer::start(&[
        "--database",
        &url,
        "--no-solve",
        "--workers",
        "1",
        "--queue",
        &queue,
        "--max-jobs",
        "1000",
    ]);
    let w = (0..workers).map(|_| ChildServer::start_worker(&["--database", &url, "--workers", "1"])).collect();
    (api, w)
}

fn run_against(plan: &Plan, s: &ChildServer) -> Outcome {
    let agent = || -> ureq::Agent {
        ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(60)))
            .build()
            .into()
    };
    let tally = Tally::default();
    let next = AtomicUsize::new(0);
    let accepted: Mutex<Vec<String>> = Mutex::new(Vec::new());
    let done = AtomicBool::new(false);
    let saturated = AtomicBool::new(false);
    let (max_queued, max_active) = (AtomicU64::new(0), AtomicU64::new(0));
    let t0 = Instant::now();
    std::thread::scope(|scope| {
        let s = &s;
        // Submitters: take a job number, submit until it is accepted, backing off on 503/429.
        for _ in 0..plan.submitters {
            scope.spawn(|| {
                let a = agent();
                let url = s.url(&format!("/v1/jobs?{}", plan.query));
                while next.fetch_add(1, Ordering::SeqCst) < plan.jobs {
                    loop {
                        let r = a.post(&url).header("Content-Type", "model/gltf+json").send(hemirad::DEFAULT_SCENE);
                        let mut r = match r {
                            Ok(r) => r,
                            Err(e) => {
                                tally.failures.lock().unwrap().push(format!("submit: {e}"));
                                break;
                            }
                        };
                        let status = r.status().as_u16();
                        tally.count("POST /v1/jobs", status);
                        let retry = r.headers().contains_key("retry-after");
                        let body = r.body_mut().read_to_string().unwrap_or_default();
                        match status {
                            202 => {
                                let v: serde_json::Value = serde_json::from_str(&body).unwrap_or_default();
                                if let Some(id) = v["id"].as_str() {
                                    accepted.lock().unwrap().push(id.to_owned());
                                }
                                break;
                            }
                            429 | 503 if retry => std::thread::sleep(Duration::from_millis(100)),
                            _ => {
                                tally.failures.lock().unwrap().push(format!("submit {status}: {body}"));
                                break;
                            }
                        }
                    }
                }
            });
        }
        // Pollers: a recent job's status and its PNG snapshot, alternately, with the validators
        // the last answers gave (as a client following the API's advice would).
        for p in 0..plan.pollers {
            let (tally, accepted, done, saturated) = (&tally, &accepted, &done, &saturated);
            scope.spawn(move || {
                let a = agent();
                let period = Duration::from_secs_f64(1.0 / plan.poll_hz);
                let mut tags: BTreeMap<String, String> = BTreeMap::new();
                let mut k = 0usize;
                while !done.load(Ordering::SeqCst) {
                    let tick = Instant::now();
                    let id = {
                        let ids = accepted.lock().unwrap();
                        // One of the last few accepted jobs: the ones being solved or waiting.
                        (!ids.is_empty()).then(|| ids[ids.len() - 1 - (p + k) % ids.len().min(6)].clone())
                    };
                    if let Some(id) = id {
                        let snapshot = k % 2 == 1;
                        let (route, path) = if snapshot {
                            ("GET /v1/jobs/{id}/image.png", format!("/v1/jobs/{id}/image.png"))
                        } else {
                            ("GET /v1/jobs/{id}", format!("/v1/jobs/{id}"))
                        };
                        let mut req = a.get(&s.url(&path));
                        if let Some(t) = tags.get(&path) {
                            req = req.header("If-None-Match", t);
                        }
                        let t = Instant::now();
                        match req.call() {
                            Ok(mut r) => {
                                let _ = r.body_mut().with_config().limit(64 << 20).read_to_vec();
                                let took = t.elapsed().as_secs_f64();
                                let status = r.status().as_u16();
                                tally.count(route, status);
                                if let Some(tag) = r.headers().get("etag").and_then(|v| v.to_str().ok()) {
                                    tags.insert(path, tag.to_owned());
                                }
                                if saturated.load(Ordering::SeqCst) {
                                    let v = if snapshot { &tally.snapshot_latency } else { &tally.status_latency };
                                    v.lock().unwrap().push(took);
                                }
                            }
                            Err(e) => tally.failures.lock().unwrap().push(format!("{route}: {e}")),
                        }
                        k += 1;
                    }
                    std::thread::sleep(period.saturating_sub(tick.elapsed()));
                }
            });
        }
        // The watcher: queue depth from the metrics, until every accepted job has finished.
        let a = agent();
        loop {
            let text = a
                .get(&s.url("/metrics"))
                .call()
                .ok()
                .and_then(|mut r| r.body_mut().read_to_string().ok())
                .unwrap_or_default();
            let (queued, running) = (jobs_in(&text, "queued"), jobs_in(&text, "running"));
            max_queued.fetch_max(queued, Ordering::SeqCst);
            max_active.fetch_max(queued + running, Ordering::SeqCst);
            saturated.store(queued > 0, Ordering::SeqCst);
            let submitted = text
                .lines()
                .find_map(|l| l.strip_prefix("hemirad_jobs_submitted_total ")?.trim().parse::<u64>().ok())
                .unwrap_or(0);
            // Jobs this process finished, or (where other processes solve) the finished jobs the store
            // holds (none is evicted in these runs).
            let finished_here = text
                .lines()
                .filter_map(|l| l.strip_prefix("hemirad_jobs_finished_total{"))
                .filter_map(|l| l.rsplit_once(' ')?.1.trim().parse::<u64>().ok())
                .sum::<u64>();
            let stored: u64 = ["converged", "stopped", "cancelled", "failed"].iter().map(|s| jobs_in(&text, s)).sum();
            let finished_all = finished_here.max(stored);
            if submitted as usize >= plan.jobs && finished_all >= submitted {
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(600), "the load run did not finish");
            std::thread::sleep(Duration::from_millis(100));
        }
        done.store(true, Ordering::SeqCst);
    });
    let wall = t0.elapsed();
    let peak_rss_mib = s.status_kib("VmHWM") as f64 / 1024.0;
    let accepted = accepted.into_inner().unwrap().len();
    Outcome {
        wall,
        tally,
        max_queued: max_queued.into_inner(),
        max_active: max_active.into_inner(),
        peak_rss_mib,
        accepted,
    }
}

/// Checks an outcome against the rules and prints its figures.
fn check(plan: &Plan, queue: u64, workers: u64, o: &Outcome) {
    let statuses = o.tally.statuses.lock().unwrap().clone();
    let failures = o.tally.failures.lock().unwrap().clone();
    let mut status = o.tally.status_latency.lock().unwrap().clone();
    let mut snapshot = o.tally.snapshot_latency.lock().unwrap().clone();
    let served: u64 = statuses.values().sum();
    eprintln!(
        "{} jobs from {} submitters, {} pollers at {} Hz: {:.1} s, {} requests ({:.0}/s)",
        plan.jobs,
        plan.submitters,
        plan.pollers,
        plan.poll_hz,
        o.wall.as_secs_f64(),
        served,
        served as f64 / o.wall.as_secs_f64()
    );
    for ((route, code), n) in &statuses {
        eprintln!("  {route:32} {code}  {n}");
    }
    let ms = |v: f64| v * 1e3;
    eprintln!(
        "  status   while saturated: n={} p50 {:.2} ms p99 {:.2} ms max {:.2} ms",
        status.len(),
        ms(percentile(&mut status, 0.5)),
        ms(percentile(&mut status, 0.99)),
        ms(percentile(&mut status, 1.0))
    );
    eprintln!(
        "  snapshot while saturated: n={} p50 {:.2} ms p99 {:.2} ms max {:.2} ms",
        snapshot.len(),
        ms(percentile(&mut snapshot, 0.5)),
        ms(percentile(&mut snapshot, 0.99)),
        ms(percentile(&mut snapshot, 1.0))
    );
    eprintln!(
        "  most jobs queued {} (queue {queue}), active {} (queue + 2 × workers {}), server peak RSS {:.1} MiB",
        o.max_queued,
        o.max_active,
        queue + 2 * workers,
        o.peak_rss_mib
    );
    assert!(failures.is_empty(), "{failures:?}");
    assert_eq!(o.accepted, plan.jobs, "every job was accepted in the end");
    for ((route, code), n) in &statuses {
        let ok = match *route {
            "POST /v1/jobs" => [202, 429, 503].contains(code),
            _ => [200, 304, 409].contains(code),
        };
        assert!(ok, "{n} × {code} from {route}");
    }
    // A worker takes its next job while the last one's results are written, and the store shows
    // that one running until they are: each worker may hold two running jobs, not more queued.
    assert!(o.max_queued <= queue, "the queue overflowed");
    assert!(o.max_active <= queue + 2 * workers, "more jobs running than the workers can hold");
    assert!(!status.is_empty() && !snapshot.is_empty(), "nothing was measured under saturation");
}

#[test]
fn a_short_load_run_sees_only_documented_refusals() {
    let plan = Plan { jobs: 10, submitters: 4, pollers: 2, poll_hz: 20.0, query: SMALL };
    let o = run(&plan, &["--workers", "1", "--queue", "4"]);
    check(&plan, 4, 1, &o);
    assert!(o.peak_rss_mib < 512.0, "{}", o.peak_rss_mib);
}

#[test]
fn a_short_load_run_against_postgresql_sees_only_documented_refusals() {
    let Some(cluster) = Cluster::start() else { return };
    let plan = Plan { jobs: 10, submitters: 4, pollers: 2, poll_hz: 20.0, query: SMALL };
    let (api, _workers) = shared(&cluster, 4, 2);
    let o = run_against(&plan, &api);
    check(&plan, 4, 2, &o);
}

/// The full run against PostgreSQL: an API node and two workers.
#[test]
#[ignore = "about a minute; run with --ignored (see the module docs)"]
fn load_200_jobs_against_postgresql_an_api_node_and_two_workers() {
    let Some(cluster) = Cluster::start() else { return };
    let plan = Plan { jobs: 200, submitters: 16, pollers: 8, poll_hz: 20.0, query: SMALL };
    let (api, _workers) = shared(&cluster, 16, 2);
    let o = run_against(&plan, &api);
    check(&plan, 16, 2, &o);
}

/// The full run behind the README's figures.
#[test]
#[ignore = "about a minute; run with --ignored (see the module docs)"]
fn load_200_jobs_from_16_clients_with_pollers_at_20_hz() {
    let plan = Plan { jobs: 200, submitters: 16, pollers: 8, poll_hz: 20.0, query: SMALL };
    let o = run(&plan, &["--workers", "2", "--queue", "16"]);
    check(&plan, 16, 2, &o);
}
