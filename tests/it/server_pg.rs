//! Scale-out on PostgreSQL (`--database`): API nodes and workers sharing a real cluster (see
//! [`super::pg`]), as processes that are killed for real. What is checked: the store's queue
//! (claim order, leases, fencing of workers that lost theirs, attempts), schema upgrades, jobs
//! that one node accepts and another solves (events, views and cancels from the API node), a
//! worker's SIGKILL costing its job only time, and a short chaos run. The long chaos run is
//! `--ignored`:
//!
//! ```sh
//! cargo test --release --test it server_pg -- --ignored --nocapture
//! ```

use super::pg::Cluster;
use super::server::*;
use super::server_process::ChildServer;
use hemirad::server::job::{attempt_base, JobRecord, JobState, SceneSummary, Source, SourceKind};
use hemirad::server::pg::{PgOptions, PgStore, MIGRATOR};
use hemirad::server::queue::{JobQueue, Lease, QueueEvent};
use hemirad::server::store::{InsertError, Persistence, UpdateError};
use hemirad::settings::Settings;
use hemirad::solver::Progress;
use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap()
}

fn opts(node: &str, queue: usize) -> PgOptions {
    PgOptions { max_jobs: 16, queue, node: node.to_owned(), connections: 4, connect_wait: PATIENCE, blob_store: None }
}

fn record(key: Option<&str>) -> JobRecord {
    let scene = SceneSummary {
        file: "s.gltf".into(),
        triangles: 1,
        elements: 1,
        patches: 1,
        emitters: 1,
        cameras: 0,
        width: 4,
        height: 3,
        warnings: Vec::new(),
    };
    let mut r = JobRecord::new(Settings::default(), scene, Duration::from_secs(60));
    r.idempotency = key.map(|k| (k.to_owned(), [7; 32]));
    r
}

fn source() -> Source {
    Source {
        kind: SourceKind::Gltf,
        file: "s.gltf".into(),
        scene: hemirad::DEFAULT_SCENE.to_vec().into(),
        parts: Vec::new(),
    }
}

/// A lease that has run out by the time the next statement runs.
const GONE: Duration = Duration::from_millis(1);
const HOUR: Duration = Duration::from_secs(3600);

#[test]
fn the_queue_claims_in_order_fences_stale_workers_and_fails_a_job_that_keeps_losing_its_lease() {
    let Some(cluster) = Cluster::start() else { return };
    let url = cluster.database();
    runtime().block_on(async {
        let a = PgStore::connect(&url, opts("node-a", 4)).await.unwrap();
        let b = PgStore::connect(&url, opts("node-b", 4)).await.unwrap();
        let mut a_events = a.events();

        let j1 = a.insert(record(Some("k1")), source()).await.unwrap().record;
        let j2 = a.insert(record(None), source()).await.unwrap().record;
        match b.insert(record(Some("k1")), source()).await {
            Err(InsertError::KeyTaken { existing, fingerprint }) => {
                assert_eq!((existing, fingerprint), (j1.id, [7; 32]))
            }
            other => panic!("an idempotency key names one job on every node: {other:?}"),
        }

        // Submission order, and never the same job twice.
        let c1 = b.claim(HOUR).await.unwrap().expect("j1 waits");
        let c2 = a.claim(HOUR).await.unwrap().expect("j2 waits");
        assert_eq!((c1.id, c2.id), (j1.id, j2.id));
        assert_eq!((c1.state, c1.revision, c1.attempt), (JobState::Running, 1, 0));
        assert!(a.claim(HOUR).await.unwrap().is_none(), "nothing else waits");

        // Only the lease holder writes.
        let p = Progress { shots: 5, unshot_fraction: 0.5, elapsed: Duration::ZERO, elements: 1 };
        assert!(matches!(a.record_progress(j1.id, c1.revision, p, 1).await, Err(UpdateError::Lost)));
        let r = b.record_progress(j1.id, c1.revision, p, 1).await.unwrap();
        assert_eq!((r.revision, r.progress.shots), (2, 5));
        assert_eq!(b.renew(j1.id, HOUR).await.unwrap(), Lease::Held { cancel: false });
        assert_eq!(a.renew(j1.id, HOUR).await.unwrap(), Lease::Lost);

        // j2's lease runs out: queued again, and its old holder can neither renew nor write.
        assert_eq!(a.renew(j2.id, GONE).await.unwrap(), Lease::Held { cancel: false });
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert_eq!(b.maintain(3).await.unwrap().requeued, vec![j2.id]);
        assert_eq!(a.renew(j2.id, HOUR).await.unwrap(), Lease::Lost);
        assert!(matches!(a.record_progress(j2.id, c2.revision, p, 1).await, Err(UpdateError::Conflict(_))));
        let again = b.claim(GONE).await.unwrap().expect("j2 is queued again");
        assert_eq!((again.id, again.attempt), (j2.id, 1));
        assert!(again.revision > attempt_base(1), "a new attempt's revisions never repeat the last one's");

        // Third lost lease: the job fails with the reason instead of taking a third worker down.
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert_eq!(a.maintain(3).await.unwrap().requeued, vec![j2.id]);
        a.claim(GONE).await.unwrap().expect("j2, a third time");
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert_eq!(a.maintain(3).await.unwrap().failed, vec![j2.id]);
        let failed = a.get(j2.id).await.unwrap().unwrap();
        assert_eq!(failed.state, JobState::Failed);
        assert!(failed.reason.as_deref().is_some_and(|r| r.contains("3 times")), "{:?}", failed.reason);

        // Cancels: a queued job ends at once; a running one is flagged for its worker, who hears it.
        let j3 = a.insert(record(None), source()).await.unwrap().record;
        let asked = b.request_cancel(j3.id).await.unwrap().unwrap();
        assert!(asked.was_live);
        assert_eq!(asked.record.state, JobState::Cancelled);
        let asked = a.request_cancel(j1.id).await.unwrap().unwrap();
        assert_eq!((asked.was_live, asked.record.state), (true, JobState::Running));
        assert_eq!(b.renew(j1.id, HOUR).await.unwrap(), Lease::Held { cancel: true });
        let heard = tokio::time::timeout(PATIENCE, async {
            loop {
                if let Ok(QueueEvent::Cancel(id)) = a_events.recv().await {
                    return id;
                }
            }
        });
        assert_eq!(heard.await.expect("a cancel event reaches every node"), j1.id);

        // The queue's bound holds across nodes (j3 is finished, j1 running: four more may wait).
        for _ in 0..4 {
            b.insert(record(None), source()).await.unwrap();
        }
        assert_eq!(a.insert(record(None), source()).await.unwrap_err(), InsertError::QueueFull { capacity: 4 });
        let counts = a.count().await.unwrap();
        assert_eq!(counts, [4, 1, 0, 0, 1, 1], "queued, running, converged, stopped, cancelled, failed");
    });
}

#[test]
fn the_schema_upgrades_an_empty_database_and_one_of_the_previous_version() {
    let Some(cluster) = Cluster::start() else { return };
    let latest = MIGRATOR.iter().map(|m| m.version).max().unwrap();
    let versions = |url: &str| {
        cluster.sql(
            Cluster::db_of(url),
            "SELECT string_agg(version::text, ',' ORDER BY version) FROM _sqlx_migrations WHERE success",
        )
    };
    let empty = cluster.database();
    let previous = cluster.database();
    runtime().block_on(async {
        PgStore::connect(&empty, opts("n", 4)).await.unwrap();
        // The previous version's schema, holding a job accepted by it.
        let pool = sqlx::PgPool::connect(&previous).await.unwrap();
        let mut first = sqlx::migrate::Migrator::DEFAULT;
        first.migrations = MIGRATOR.iter().filter(|m| m.version < latest).cloned().collect::<Vec<_>>().into();
        first.run(&pool).await.unwrap();
        let old = PgStore::over(pool, opts("old", 4)).unwrap();
        let job = old.insert(record(Some("kept")), source()).await.unwrap().record;
        drop(old);
        let store = PgStore::connect(&previous, opts("new", 4)).await.unwrap();
        let claimed = store.claim(HOUR).await.unwrap().expect("the job survives the upgrade");
        assert_eq!((claimed.id, claimed.idempotency.clone()), (job.id, job.idempotency.clone()));
        let kept = store.submission(job.id).await.unwrap().unwrap();
        assert_eq!(kept.scene, hemirad::DEFAULT_SCENE);
        // A table of the new version works on the upgraded database.
        assert!(store.snapshot_version(job.id).await.unwrap().is_none());
    });
    let all: Vec<String> = MIGRATOR.iter().map(|m| m.version.to_string()).collect();
    assert_eq!(versions(&empty), all.join(","));
    assert_eq!(versions(&previous), all.join(","));
}

// ---------------------------------------------------------------------------------------------
// Processes.

fn api_node(url: &str) -> ChildServer {
    ChildServer::start(&["--database", url, "--no-solve", "--workers", "1", "--queue", "200", "--max-jobs", "400"])
}

fn worker(url: &str, lease: &str) -> ChildServer {
    ChildServer::start_worker(&[
        "--database",
        url,
        "--workers",
        "1",
        "--snapshot-interval",
        "20ms",
        "--snapshot-store-interval",
        "50ms",
        "--lease",
        lease,
    ])
}

/// What a single process (memory store) serves for a Cornell box job with `query`: the PNG and EXR.
fn reference(query: &str) -> (Vec<u8>, Vec<u8>) {
    let s = TestServer::start(test_config());
    let id = submit_cornell(&s, query);
    wait_state(&s, &id, "converged");
    let png = get(&s.url(&format!("/v1/jobs/{id}/image.png")));
    let exr = get(&s.url(&format!("/v1/jobs/{id}/image.exr")));
    assert_eq!((png.status, exr.status), (200, 200));
    (png.body, exr.body)
}

fn outputs(s: &impl Service, id: &str) -> (Vec<u8>, Vec<u8>) {
    let png = get(&s.url(&format!("/v1/jobs/{id}/image.png")));
    let exr = get(&s.url(&format!("/v1/jobs/{id}/image.exr")));
    assert_eq!((png.status, exr.status), (200, 200), "{}", String::from_utf8_lossy(&png.body));
    (png.body, exr.body)
}

/// The worker process whose lease holds the job now, if any (lease holders are named
/// `HOST-PID-TAG`).
fn holder(cluster: &Cluster, url: &str, id: &str) -> Option<u32> {
    let by = cluster
        .sql(Cluster::db_of(url), &format!("SELECT coalesce(locked_by, '') FROM hemirad_jobs WHERE id = '{id}'"));
    by.rsplit('-').nth(1).and_then(|pid| pid.parse().ok())
}

#[test]
fn an_api_node_serves_what_a_worker_solves_and_its_cancels_reach_the_worker() {
    let Some(cluster) = Cluster::start() else { return };
    let url = cluster.database();
    let api = api_node(&url);
    // An hour's lease: its renewals, every quarter of it, never carry the cancel below.
    let _w = worker(&url, "1h");
    let id = submit_cornell(&api, SMALL);
    let events = read_events(&api.url(&format!("/v1/jobs/{id}/events")));
    let states: Vec<&str> =
        events.iter().filter(|e| e.event == "state").filter_map(|e| e.data["state"].as_str()).collect();
    assert_eq!(states.last(), Some(&"converged"), "{states:?}");
    assert!(states.contains(&"running") || states[0] == "converged", "{states:?}");
    let ids: Vec<u64> = events.iter().map(|e| e.id.parse().unwrap()).collect();
    assert!(ids.windows(2).all(|w| w[0] < w[1]), "event ids rise: {ids:?}");
    assert_eq!(outputs(&api, &id), reference(SMALL), "the bytes a single process makes");

    let long = submit_cornell(&api, LONG);
    let t = Instant::now();
    let png = loop {
        let a = get(&api.url(&format!("/v1/jobs/{long}/image.png")));
        if a.status == 200 {
            break a;
        }
        assert_eq!(a.status, 409, "{}", String::from_utf8_lossy(&a.body));
        assert!(t.elapsed() < PATIENCE, "no snapshot of the running job reached the API node");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(decode_png(&png.body).dimensions(), (32, 24));
    let small = get(&api.url(&format!("/v1/jobs/{long}/image.png?width=16")));
    assert_eq!(small.status, 200, "{}", String::from_utf8_lossy(&small.body));
    assert_eq!(decode_png(&small.body).dimensions(), (16, 12), "another view, rendered on the API node");
    // The stored snapshot moves on while the job runs: a tag is current until the next one.
    let mut tag = png.header("etag").unwrap();
    loop {
        let again = get_with(&api.url(&format!("/v1/jobs/{long}/image.png")), "if-none-match", &tag);
        if again.status == 304 {
            break;
        }
        assert_eq!(again.status, 200);
        let newer = again.header("etag").unwrap();
        assert_ne!(newer, tag, "a 200 to If-None-Match of the current tag");
        tag = newer;
        assert!(t.elapsed() < PATIENCE, "never a 304 for the running job's current tag");
    }
    let asked = Instant::now();
    let cancelled = post_empty(&api.url(&format!("/v1/jobs/{long}/cancel")));
    assert_eq!(cancelled.status, 202);
    let j = wait_state(&api, &long, "cancelled");
    eprintln!("cancel on the API node to cancelled by the worker: {:.0} ms", asked.elapsed().as_secs_f64() * 1e3);
    assert_eq!(j["reason"], "cancelled by request");
}

#[test]
fn with_a_blob_store_snapshots_and_results_are_objects_in_a_shared_folder() {
    let Some(cluster) = Cluster::start() else { return };
    let url = cluster.database();
    let folder = tempfile::tempdir().unwrap();
    let blobs = format!("file://{}", folder.path().display());
    let api = ChildServer::start(&["--database", &url, "--no-solve", "--blob-store", &blobs]);
    let _w = ChildServer::start_worker(&[
        "--database",
        &url,
        "--blob-store",
        &blobs,
        "--workers",
        "1",
        "--snapshot-interval",
        "20ms",
        "--snapshot-store-interval",
        "50ms",
    ]);
    let objects =
        |id: &str| -> usize { std::fs::read_dir(folder.path().join("jobs").join(id)).map_or(0, |d| d.count()) };
    let id = submit_cornell(&api, SMALL);
    wait_state(&api, &id, "converged");
    assert_eq!(outputs(&api, &id), reference(SMALL), "the bytes a single process makes");
    let db = Cluster::db_of(&url);
    let rows = cluster.sql(
        db,
        &format!(
            "SELECT (SELECT count(*) FROM hemirad_results WHERE job_id = '{id}' AND bytes IS NULL) || ' ' || \
             (SELECT count(*) FROM hemirad_final_snapshots WHERE job_id = '{id}' AND snapshot IS NULL)"
        ),
    );
    let results: usize = rows.split(' ').next().unwrap().parse().unwrap();
    assert!(results > 0 && rows.ends_with(" 1"), "the rows name objects: {rows}");
    assert!(objects(&id) > results, "the results and the last snapshot are files of the folder");

    // A running job's views on the API node come from the worker's objects.
    let long = submit_cornell(&api, LONG);
    let t = Instant::now();
    while get(&api.url(&format!("/v1/jobs/{long}/image.png?width=16"))).status != 200 {
        assert!(t.elapsed() < PATIENCE, "no view of the running job");
        std::thread::sleep(Duration::from_millis(20));
    }
    let inline = cluster
        .sql(db, &format!("SELECT count(*) FROM hemirad_snapshots WHERE job_id = '{long}' AND image IS NOT NULL"));
    assert_eq!(inline, "0");
    assert_eq!(post_empty(&api.url(&format!("/v1/jobs/{long}/cancel"))).status, 202);
    wait_state(&api, &long, "cancelled");

    // A job's objects go with it.
    assert_eq!(delete(&api.url(&format!("/v1/jobs/{id}"))).status, 204);
    assert_eq!(objects(&id), 0, "the deleted job's objects are gone");
}

/// A job of a few seconds.
const MEDIUM: &str = "elements=6000&hemicube=64&threshold=0.001&width=32&height=24";

/// Waits until a worker reports shots of job `id`; the lease holder's process id.
fn mid_solve(cluster: &Cluster, url: &str, api: &ChildServer, id: &str) -> u32 {
    let t = Instant::now();
    loop {
        if let Some(pid) = holder(cluster, url, id) {
            if job(api, id)["progress"]["shots"].as_u64().unwrap_or(0) > 0 {
                return pid;
            }
        }
        assert!(t.elapsed() < PATIENCE, "the job never started");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn a_worker_whose_database_goes_away_keeps_its_solve_and_reports_when_it_is_back() {
    let Some(cluster) = Cluster::start() else { return };
    let url = cluster.database();
    let api = api_node(&url);
    // A lease longer than the outage: the job stays this worker's.
    let w = worker(&url, "1m");
    let id = submit_cornell(&api, MEDIUM);
    assert_eq!(mid_solve(&cluster, &url, &api, &id), w.pid());
    cluster.stop();
    std::thread::sleep(Duration::from_secs(2));
    cluster.start_again();
    let j = wait_state(&api, &id, "converged");
    assert_eq!(j["state"], "converged");
    let db = Cluster::db_of(&url);
    let claims = cluster.sql(db, &format!("SELECT claims || ' ' || lost_leases FROM hemirad_jobs WHERE id = '{id}'"));
    assert_eq!(claims, "1 0", "the solve went on through the outage: claimed once, no lease lost");
    assert_eq!(outputs(&api, &id), reference(MEDIUM));
    let next = submit_cornell(&api, SMALL);
    wait_state(&api, &next, "converged");
}

#[test]
fn a_worker_killed_mid_solve_costs_its_job_only_time() {
    let Some(cluster) = Cluster::start() else { return };
    let url = cluster.database();
    let api = api_node(&url);
    let mut workers: Vec<ChildServer> = (0..2).map(|_| worker(&url, "2s")).collect();
    let id = submit_cornell(&api, MEDIUM);
    let pid = mid_solve(&cluster, &url, &api, &id);
    let k = workers.iter().position(|w| w.pid() == pid).expect("a worker holds the job");
    workers[k].kill();
    let killed = Instant::now();
    let other = workers[1 - k].pid();
    while holder(&cluster, &url, &id) != Some(other) {
        assert!(killed.elapsed() < PATIENCE, "no other worker took the job over");
        std::thread::sleep(Duration::from_millis(10));
    }
    eprintln!("SIGKILL to running elsewhere: {:.2} s (lease 2 s)", killed.elapsed().as_secs_f64());
    let j = wait_state(&api, &id, "converged");
    assert_eq!(j["state"], "converged");
    assert_eq!(outputs(&api, &id), reference(MEDIUM), "the second attempt makes the same bytes");
}

// ---------------------------------------------------------------------------------------------
// Chaos.

struct Chaos {
    jobs: usize,
    workers: usize,
    worker_kills: usize,
    api_kills: usize,
    database_restarts: usize,
    query: &'static str,
}

/// Records every change into a final state, so that a job finished twice is seen.
const AUDIT: &str = "CREATE TABLE chaos_finals (id uuid, state text, revision bigint); \
    CREATE FUNCTION chaos_audit() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN \
      IF NEW.state NOT IN ('queued', 'running') AND (OLD.state IN ('queued', 'running') OR OLD.revision <> NEW.revision) THEN \
        INSERT INTO chaos_finals VALUES (NEW.id, NEW.state, NEW.revision); END IF; RETURN NEW; END $$; \
    CREATE TRIGGER chaos_audit AFTER UPDATE ON hemirad_jobs FOR EACH ROW EXECUTE FUNCTION chaos_audit();";

fn chaos(plan: &Chaos) {
    let Some(cluster) = Cluster::start() else { return };
    let url = cluster.database();
    let db = Cluster::db_of(&url).to_owned();
    let mut api = api_node(&url);
    cluster.sql(&db, AUDIT);
    let mut workers: Vec<ChildServer> = (0..plan.workers).map(|_| worker(&url, "2s")).collect();
    let expected = reference(plan.query);
    let t0 = Instant::now();
    let mut accepted = Vec::new();
    for _ in 0..plan.jobs {
        accepted.push(submit_cornell(&api, plan.query));
    }
    // Faults, spread over the run: each waits for a job to be mid-solve (shots reported) first.
    let mut faults: Vec<&str> = Vec::new();
    faults.extend(std::iter::repeat_n("worker", plan.worker_kills));
    faults.extend(std::iter::repeat_n("api", plan.api_kills));
    faults.extend(std::iter::repeat_n("database", plan.database_restarts));
    // Interleave: worker, api, worker, database, worker …
    faults.sort_by_key(|f| if *f == "worker" { 0 } else { 1 });
    let mut order = Vec::new();
    let (mut w, mut o): (Vec<_>, Vec<_>) = faults.into_iter().partition(|f| *f == "worker");
    while !w.is_empty() || !o.is_empty() {
        if let Some(f) = w.pop() {
            order.push(f);
        }
        if let Some(f) = o.pop() {
            order.push(f);
        }
    }
    let mut done = (0usize, 0usize, 0usize);
    for fault in order {
        let t = Instant::now();
        // A job mid-solve on a live worker (a killed worker's jobs keep its name until their
        // lease runs out).
        let running = loop {
            let held = cluster.sql(&db, "SELECT locked_by FROM hemirad_jobs WHERE state = 'running' AND shots > 0");
            let live = held
                .lines()
                .filter_map(|by| by.rsplit('-').nth(1)?.parse::<u32>().ok())
                .find(|pid| workers.iter().any(|w| w.pid() == *pid));
            if let Some(pid) = live {
                break pid;
            }
            assert!(t.elapsed() < PATIENCE * 5, "no job was mid-solve for the next fault");
            std::thread::sleep(Duration::from_millis(10));
        };
        match fault {
            "worker" => {
                if let Some(k) = workers.iter().position(|w| w.pid() == running) {
                    workers[k].kill();
                    workers[k] = worker(&url, "2s");
                    done.0 += 1;
                }
            }
            "api" => {
                api.kill();
                api = api_node(&url);
                done.1 += 1;
            }
            _ => {
                cluster.restart();
                done.2 += 1;
            }
        }
    }
    // Every accepted job ends, exactly once, with the bytes of a single-process run.
    let mut states: BTreeMap<String, usize> = BTreeMap::new();
    for id in &accepted {
        let t = Instant::now();
        let j = loop {
            let a = get(&api.url(&format!("/v1/jobs/{id}")));
            if a.status == 200
                && ["converged", "stopped", "cancelled", "failed"].contains(&a.json()["state"].as_str().unwrap_or(""))
            {
                break a.json();
            }
            assert!(t.elapsed() < PATIENCE * 5, "job {id} never finished");
            std::thread::sleep(Duration::from_millis(50));
        };
        *states.entry(j["state"].as_str().unwrap().to_owned()).or_default() += 1;
        assert_eq!(j["state"], "converged", "{j}");
        assert!(outputs(&api, id) == expected, "job {id}: not the bytes of a single-process run");
    }
    let wall = t0.elapsed();
    let finals = cluster.sql(&db, "SELECT id::text || ' ' || count(*) FROM chaos_finals GROUP BY id");
    let finals: BTreeMap<String, usize> =
        finals.lines().filter_map(|l| l.split_once(' ')).map(|(id, n)| (id.to_owned(), n.parse().unwrap())).collect();
    let twice: Vec<_> = finals.iter().filter(|(_, &n)| n != 1).collect();
    let ids: BTreeSet<&String> = accepted.iter().collect();
    let attempts =
        cluster.sql(&db, "SELECT coalesce(sum(attempt), 0) || ' ' || coalesce(sum(lost_leases), 0) FROM hemirad_jobs");
    // What a finished job holds: its rows as stored (TOAST-compressed), and the tables' size on
    // disk after a vacuum gave back the dead versions that progress updates leave.
    let live = cluster.sql(
        &db,
        "SELECT (SELECT coalesce(sum(pg_column_size(t.*)), 0) FROM hemirad_jobs t) \
         + (SELECT coalesce(sum(pg_column_size(t.*)), 0) FROM hemirad_submissions t) \
         + (SELECT coalesce(sum(pg_column_size(t.*)), 0) FROM hemirad_results t) \
         + (SELECT coalesce(sum(pg_column_size(t.*)), 0) FROM hemirad_final_snapshots t) \
         + (SELECT coalesce(sum(pg_column_size(t.*)), 0) FROM hemirad_snapshots t)",
    );
    cluster.sql(&db, "VACUUM FULL");
    let disk = cluster.sql(
        &db,
        "SELECT pg_total_relation_size('hemirad_jobs') + pg_total_relation_size('hemirad_submissions') \
         + pg_total_relation_size('hemirad_results') + pg_total_relation_size('hemirad_final_snapshots') \
         + pg_total_relation_size('hemirad_snapshots')",
    );
    let per_job = |total: &str| total.parse::<f64>().unwrap_or(0.0) / plan.jobs as f64;
    let per_job = format!("{:.0} (on disk after VACUUM FULL: {:.0})", per_job(&live), per_job(&disk));
    eprintln!(
        "chaos: {} jobs accepted, {:?} final, {} final once, {} final twice, none lost; {} worker kills, {} API kills, \
         {} database restarts; attempts beyond the first and lost leases: {attempts}; {:.1} s; database bytes per job {}",
        accepted.len(),
        states,
        finals.len() - twice.len(),
        twice.len(),
        done.0,
        done.1,
        done.2,
        wall.as_secs_f64(),
        per_job
    );
    assert!(twice.is_empty(), "finished more than once: {twice:?}");
    assert_eq!(finals.keys().collect::<BTreeSet<_>>(), ids, "every accepted job finished once");
    assert_eq!(done, (plan.worker_kills, plan.api_kills, plan.database_restarts));
}

#[test]
fn chaos_short_kills_workers_the_api_node_and_restarts_the_database() {
    chaos(&Chaos {
        jobs: 16,
        workers: 3,
        worker_kills: 2,
        api_kills: 1,
        database_restarts: 1,
        query: "elements=3000&hemicube=48&threshold=0.002&width=32&height=24",
    });
}

/// The issue's run: 100 jobs of a few seconds each, three worker kills, one API node kill and a
/// database restart.
#[test]
#[ignore = "minutes; run with --ignored (see the module docs)"]
fn chaos_100_jobs_three_worker_kills_an_api_kill_and_a_database_restart() {
    chaos(&Chaos {
        jobs: 100,
        workers: 3,
        worker_kills: 3,
        api_kills: 1,
        database_restarts: 1,
        query: "elements=8000&hemicube=64&threshold=0.001&width=64&height=48",
    });
}

/// Jobs per minute through the database with one worker process and with two (one solver thread
/// each), and with one process of two threads, on small scenes.
#[test]
#[ignore = "a minute or two; run with --ignored --nocapture (see the module docs)"]
fn throughput_of_one_worker_process_against_two() {
    let Some(cluster) = Cluster::start() else { return };
    const JOBS: usize = 30;
    for (processes, threads) in [(1, "1"), (2, "1"), (1, "2")] {
        let url = cluster.database();
        let api = api_node(&url);
        let workers: Vec<ChildServer> =
            (0..processes).map(|_| ChildServer::start_worker(&["--database", &url, "--workers", threads])).collect();
        let t = Instant::now();
        let ids: Vec<String> = (0..JOBS).map(|_| submit_cornell(&api, SMALL)).collect();
        for id in &ids {
            wait_state(&api, id, "converged");
        }
        let minutes = t.elapsed().as_secs_f64() / 60.0;
        eprintln!(
            "{processes} worker process(es) × --workers {threads}: {JOBS} jobs ({SMALL}) in {:.1} s, {:.0} jobs per minute",
            minutes * 60.0,
            JOBS as f64 / minutes
        );
        drop(workers);
    }
}
