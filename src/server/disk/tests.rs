use super::*;
use crate::server::job::{SceneSummary, Snapshot, SnapshotValues, SourceKind};
use crate::settings::Settings;
use std::sync::mpsc;

fn record() -> JobRecord {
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
    JobRecord::new(Settings::default(), scene, Duration::from_secs(3600))
}

fn source() -> Source {
    Source { kind: SourceKind::Gltf, file: "s.gltf".into(), scene: Bytes::from_static(b"{}"), parts: Vec::new() }
}

fn open(dir: &Path) -> (FileStore, Recovery) {
    FileStore::open(dir, 16, Faults::default()).unwrap()
}

fn results(snapshot: Snapshot) -> Results {
    let files = vec![(Format::PNG, Bytes::from_static(b"png bytes")), (Format::REPORT, Bytes::from_static(b"{}"))];
    Results { snapshot: Arc::new(snapshot), files }
}

/// A model of two elements (one unit quad), for snapshots to belong to.
fn two_elements() -> Arc<crate::model::Model> {
    let mut scene = crate::scene::Scene::new();
    let m = scene.add_material(crate::scene::Material::gltf_default());
    let p = vec![glam::Vec3::ZERO, glam::Vec3::X, glam::Vec3::new(1.0, 1.0, 0.0), glam::Vec3::Y];
    scene.add_surface("quad", m, p, vec![[0, 1, 2], [0, 2, 3]]).unwrap();
    Arc::new(crate::model::Model::of(&scene, &crate::mesh::MeshSettings::new(2)))
}

fn snapshot() -> Snapshot {
    let values = SnapshotValues {
        version: 3,
        display: vec![Default::default(); 2],
        radiosity: vec![Default::default(); 2],
        progress: Progress { shots: 1, unshot_fraction: 0.5, elapsed: Duration::ZERO, elements: 2 },
        energy: Default::default(),
        ambient: Default::default(),
        max_row_sum: 1.0,
        stop: None,
    };
    values.of(two_elements()).unwrap()
}

#[tokio::test]
async fn a_job_started_over_after_a_crash_never_reuses_a_revision() {
    let tmp = tempfile::tempdir().unwrap();
    let mut seen = Vec::new();
    let id = {
        let (store, _) = open(tmp.path());
        let r = store.insert(record(), source()).await.unwrap().record;
        let mut r = store.record_state(r.id, r.revision, Transition::Start { at: SystemTime::now() }).await.unwrap();
        // Progress revisions live in memory only; the process dies before any is written.
        for shots in 1..20 {
            seen.push(r.revision);
            let p = Progress { shots, unshot_fraction: 0.5, elapsed: Duration::ZERO, elements: 1 };
            r = store.record_progress(r.id, r.revision, p, shots).await.unwrap();
        }
        seen.push(r.revision);
        r.id
    };
    let (store, recovery) = open(tmp.path());
    assert_eq!(recovery.requeue, vec![id]);
    let r = store.get(id).await.unwrap().unwrap();
    assert_eq!((r.state, r.attempt), (JobState::Queued, 1));
    assert!(seen.iter().all(|&old| r.revision > old), "revision {} was used before the crash: {seen:?}", r.revision);
}

#[tokio::test]
async fn stored_results_are_hashed_once_and_damage_is_still_found() {
    let tmp = tempfile::tempdir().unwrap();
    let (store, _) = open(tmp.path());
    let id = store.insert(record(), source()).await.unwrap().record.id;
    store.put_results(id, &results(snapshot())).await.unwrap();
    for _ in 0..3 {
        assert_eq!(store.result(id, Format::PNG).await.unwrap().as_deref(), Some(&b"png bytes"[..]));
    }
    assert_eq!(store.disk.hashed.load(Ordering::Relaxed), 1, "hashed on the first read only");
    assert_eq!(store.result(id, Format::EXR).await.unwrap(), None, "not stored");
    // Rewritten in place (same length, another time stamp): checked again, and refused.
    let path = tmp.path().join(JOBS).join(id.to_string()).join("image.png");
    fs::write(&path, b"PNG BYTES").unwrap();
    fs::File::options()
        .write(true)
        .open(&path)
        .unwrap()
        .set_modified(SystemTime::now() + Duration::from_secs(5))
        .unwrap();
    assert_eq!(store.result(id, Format::PNG).await.unwrap(), None);
}

#[tokio::test]
async fn one_jobs_writes_do_not_wait_for_anothers() {
    let tmp = tempfile::tempdir().unwrap();
    let (store, _) = open(tmp.path());
    let a = store.insert(record(), source()).await.unwrap().record;
    let b = store.insert(record(), source()).await.unwrap().record;
    // Job a's folder is busy (as during the fsyncs of its results)…
    let files = store.disk.files(a.id);
    let _busy = lock(&files);
    // …and job b's state change is written regardless.
    let (tx, rx) = mpsc::channel();
    let disk = store.disk.clone();
    std::thread::spawn(move || {
        disk.persist(b.id);
        let _ = tx.send(());
    });
    assert!(rx.recv_timeout(Duration::from_secs(60)).is_ok(), "job b waited for job a's lock");
}

#[tokio::test]
async fn a_deletion_cut_short_is_finished_at_the_next_start() {
    let tmp = tempfile::tempdir().unwrap();
    let faults = Faults::default();
    let id = {
        let (store, _) = FileStore::open(tmp.path(), 16, faults.clone()).unwrap();
        let id = store.insert(record(), source()).await.unwrap().record.id;
        store.put_results(id, &results(snapshot())).await.unwrap();
        faults.crash_mid_delete.store(true, Ordering::SeqCst);
        assert!(store.remove(id).await.unwrap().is_some());
        id
    };
    let (store, recovery) = open(tmp.path());
    assert!(store.get(id).await.unwrap().is_none(), "a deleted job came back");
    assert!(recovery.quarantined.is_empty(), "{:?}", recovery.quarantined);
    assert_eq!(recovery.trash, 1);
    for sub in [JOBS, TRASH, QUARANTINE] {
        assert_eq!(fs::read_dir(tmp.path().join(sub)).unwrap().count(), 0, "{sub} is not empty");
    }
}

#[test]
fn the_quarantine_keeps_its_newest_entries_within_its_bounds() {
    let tmp = tempfile::tempdir().unwrap();
    let q = tmp.path().join(QUARANTINE);
    fs::create_dir_all(&q).unwrap();
    let now = SystemTime::now();
    let n = QUARANTINE_KEEP + 5;
    for i in 0..n {
        let dir = q.join(format!("entry-{i:03}"));
        fs::create_dir(&dir).unwrap();
        fs::write(dir.join("job.json"), b"{").unwrap();
        // entry-000 is the oldest; the last one is older than the age limit would allow, by date
        // alone it would be kept.
        let age = Duration::from_secs((n - i) as u64 * 60);
        fs::File::open(&dir).unwrap().set_modified(now - age).unwrap();
    }
    let stale = q.join("stale.txt");
    fs::write(&stale, b"x").unwrap();
    fs::File::options().write(true).open(&stale).unwrap().set_modified(now - QUARANTINE_MAX_AGE * 2).unwrap();
    let (_, recovery) = open(tmp.path());
    let mut kept: Vec<String> =
        fs::read_dir(&q).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    kept.sort();
    assert_eq!(kept.len(), QUARANTINE_KEEP);
    assert_eq!(kept[0], "entry-005", "the oldest go first");
    assert_eq!(recovery.quarantine_pruned, 6);
}

#[tokio::test]
async fn results_that_could_not_be_written_leave_the_job_unfinished_on_disk() {
    let tmp = tempfile::tempdir().unwrap();
    let faults = Faults::default();
    let id = {
        let (store, _) = FileStore::open(tmp.path(), 16, faults.clone()).unwrap();
        let r = store.insert(record(), source()).await.unwrap().record;
        let r = store.record_state(r.id, r.revision, Transition::Start { at: SystemTime::now() }).await.unwrap();
        faults.disk_full.store(true, Ordering::SeqCst);
        assert!(store.put_results(r.id, &results(snapshot())).await.is_err());
        faults.disk_full.store(false, Ordering::SeqCst);
        let done = Transition::Finish { state: JobState::Converged, stop: None, reason: None, at: SystemTime::now() };
        let r = store.record_state(r.id, r.revision, done).await.unwrap();
        assert_eq!(r.state, JobState::Converged, "finished in memory");
        r.id
    };
    let (store, recovery) = open(tmp.path());
    assert_eq!(recovery.requeue, vec![id], "runs again");
    assert_eq!(store.get(id).await.unwrap().unwrap().state, JobState::Queued);
}
