//! Where jobs live: a narrow storage interface and its in-memory implementation.
//!
//! Handlers and the job manager see only [`JobStore`]; nothing else about storage. A durable store
//! (files on disk, or a database plus object storage) implements the same methods: records are
//! small and change a few times a second per running job; the model (the meshed scene, needed to
//! render new views) and snapshots are large and written rarely. Live machinery — cancellation
//! tokens, progress channels, thread pools — is not storage and stays in the manager.
//!
//! Methods are synchronous and must return quickly (no waiting on other requests): handlers call
//! them from async code and the manager calls them between solver snapshots.

use super::job::{Fingerprint, JobId, JobRecord, Snapshot};
use crate::pipeline::Prepared;
use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::SystemTime;
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum InsertError {
    /// Every slot holds a queued or running job, or one not yet expired that cannot be evicted.
    #[error("the server holds {capacity} jobs, its limit, and none of them can be evicted")]
    Full { capacity: usize },
    /// The idempotency key already names a job.
    #[error("the idempotency key is already used by job {existing}")]
    KeyTaken { existing: JobId, fingerprint: Fingerprint },
}

/// Storage of job records, their models and their latest snapshots.
pub trait JobStore: Send + Sync {
    /// Adds a job with its model. At capacity, the finished job that finished first is evicted to
    /// make room; if no job is finished, the insert fails.
    fn insert(&self, job: JobRecord, model: Arc<Prepared>) -> Result<Arc<JobRecord>, InsertError>;
    fn get(&self, id: JobId) -> Option<Arc<JobRecord>>;
    /// All jobs, oldest first.
    fn list(&self) -> Vec<Arc<JobRecord>>;
    /// Changes a record in place (bumping its revision) and returns the new version; `None` if the
    /// job is gone.
    fn update(&self, id: JobId, change: &mut dyn FnMut(&mut JobRecord)) -> Option<Arc<JobRecord>>;
    /// Replaces the job's snapshot (ignored if the job is gone).
    fn put_snapshot(&self, id: JobId, snapshot: Arc<Snapshot>);
    fn snapshot(&self, id: JobId) -> Option<Arc<Snapshot>>;
    /// The meshed scene, for rendering and reports.
    fn model(&self, id: JobId) -> Option<Arc<Prepared>>;
    /// The job an idempotency key names, and the fingerprint of its submission.
    fn by_idempotency_key(&self, key: &str) -> Option<(JobId, Fingerprint)>;
    /// Deletes a job and everything stored with it.
    fn remove(&self, id: JobId) -> Option<Arc<JobRecord>>;
    /// Deletes every job whose expiry time has passed; returns their ids.
    fn expire(&self, now: SystemTime) -> Vec<JobId>;
}

struct Entry {
    record: Arc<JobRecord>,
    model: Arc<Prepared>,
    snapshot: Option<Arc<Snapshot>>,
}

#[derive(Default)]
struct Inner {
    /// By id; UUIDv7 ids sort by creation, so iteration is oldest first.
    jobs: BTreeMap<JobId, Entry>,
    keys: HashMap<String, (JobId, Fingerprint)>,
}

impl Inner {
    /// Takes a job out; the caller drops it after releasing the lock, since freeing a large mesh
    /// takes a while.
    fn remove(&mut self, id: JobId) -> Option<Entry> {
        let e = self.jobs.remove(&id)?;
        if let Some((key, _)) = &e.record.idempotency {
            self.keys.remove(key);
        }
        Some(e)
    }
}

/// Jobs in memory, behind one mutex that is only ever held for a map operation and an `Arc` clone.
pub struct MemoryStore {
    capacity: usize,
    inner: Mutex<Inner>,
}

impl MemoryStore {
    /// A store that holds at most `capacity` jobs.
    pub fn new(capacity: usize) -> Self {
        MemoryStore { capacity, inner: Mutex::new(Inner::default()) }
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panic while holding the lock cannot leave a map half-changed (every change is one
        // insert or remove), so a poisoned lock is still usable.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl JobStore for MemoryStore {
    fn insert(&self, job: JobRecord, model: Arc<Prepared>) -> Result<Arc<JobRecord>, InsertError> {
        let mut g = self.lock();
        let mut evicted = None;
        if let Some((key, _)) = &job.idempotency {
            if let Some(&(existing, fingerprint)) = g.keys.get(key) {
                return Err(InsertError::KeyTaken { existing, fingerprint });
            }
        }
        if g.jobs.len() >= self.capacity {
            let oldest_finished = g
                .jobs
                .values()
                .filter(|e| e.record.state.is_terminal())
                .min_by_key(|e| e.record.finished)
                .map(|e| e.record.id);
            match oldest_finished {
                Some(id) => evicted = g.remove(id),
                None => return Err(InsertError::Full { capacity: self.capacity }),
            }
        }
        let record = Arc::new(job);
        if let Some((key, fp)) = &record.idempotency {
            g.keys.insert(key.clone(), (record.id, *fp));
        }
        g.jobs.insert(record.id, Entry { record: record.clone(), model, snapshot: None });
        drop(g);
        drop(evicted);
        Ok(record)
    }

    fn get(&self, id: JobId) -> Option<Arc<JobRecord>> {
        self.lock().jobs.get(&id).map(|e| e.record.clone())
    }

    fn list(&self) -> Vec<Arc<JobRecord>> {
        self.lock().jobs.values().map(|e| e.record.clone()).collect()
    }

    fn update(&self, id: JobId, change: &mut dyn FnMut(&mut JobRecord)) -> Option<Arc<JobRecord>> {
        let mut g = self.lock();
        let e = g.jobs.get_mut(&id)?;
        let mut r = (*e.record).clone();
        change(&mut r);
        r.revision = e.record.revision + 1;
        e.record = Arc::new(r);
        Some(e.record.clone())
    }

    fn put_snapshot(&self, id: JobId, snapshot: Arc<Snapshot>) {
        if let Some(e) = self.lock().jobs.get_mut(&id) {
            e.snapshot = Some(snapshot);
        }
    }

    fn snapshot(&self, id: JobId) -> Option<Arc<Snapshot>> {
        self.lock().jobs.get(&id).and_then(|e| e.snapshot.clone())
    }

    fn model(&self, id: JobId) -> Option<Arc<Prepared>> {
        self.lock().jobs.get(&id).map(|e| e.model.clone())
    }

    fn by_idempotency_key(&self, key: &str) -> Option<(JobId, Fingerprint)> {
        self.lock().keys.get(key).copied()
    }

    fn remove(&self, id: JobId) -> Option<Arc<JobRecord>> {
        let removed = self.lock().remove(id);
        removed.map(|e| e.record.clone())
    }

    fn expire(&self, now: SystemTime) -> Vec<JobId> {
        let mut g = self.lock();
        let due: Vec<JobId> =
            g.jobs.values().filter(|e| e.record.expires.is_some_and(|t| t <= now)).map(|e| e.record.id).collect();
        let gone: Vec<Entry> = due.iter().filter_map(|&id| g.remove(id)).collect();
        drop(g);
        drop(gone);
        due
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::{self, Caps, JobSettings};
    use crate::scene::{self, ImportLimits, NoExternal};
    use crate::server::job::{JobState, SceneSummary};
    use std::time::Duration;

    fn model() -> Arc<Prepared> {
        let scene =
            scene::load_slice(crate::DEFAULT_SCENE, &NoExternal, "cornell.gltf", &ImportLimits::default()).unwrap();
        let settings = JobSettings { elements: 50, ..JobSettings::default() };
        Arc::new(pipeline::prepare(scene, &settings, &Caps::default(), 0.0).unwrap())
    }

    fn record(m: &Prepared, key: Option<&str>) -> JobRecord {
        let mut r = JobRecord::new(m.settings.clone(), SceneSummary::of(m, "cornell.gltf"), Duration::from_secs(60));
        r.idempotency = key.map(|k| (k.to_owned(), [7; 32]));
        r
    }

    fn finish(store: &MemoryStore, id: JobId, at: SystemTime) {
        store.update(id, &mut |r| {
            r.state = JobState::Converged;
            r.finished = Some(at);
            r.expires = Some(at + r.retention);
        });
    }

    #[test]
    fn full_stores_evict_the_first_finished_job_and_refuse_when_none_is() {
        let m = model();
        let store = MemoryStore::new(2);
        let a = store.insert(record(&m, None), m.clone()).unwrap().id;
        let b = store.insert(record(&m, Some("k")), m.clone()).unwrap().id;
        let e = store.insert(record(&m, None), m.clone()).unwrap_err();
        assert_eq!(e, InsertError::Full { capacity: 2 });
        let now = SystemTime::now();
        finish(&store, b, now);
        finish(&store, a, now + Duration::from_secs(1));
        let c = store.insert(record(&m, None), m.clone()).unwrap().id;
        assert!(store.get(b).is_none(), "b finished first and goes first");
        assert!(store.by_idempotency_key("k").is_none(), "its key goes with it");
        assert_eq!(store.list().iter().map(|r| r.id).collect::<Vec<_>>(), vec![a, c]);
    }

    #[test]
    fn keys_are_unique_revisions_grow_and_expiry_removes_jobs() {
        let m = model();
        let store = MemoryStore::new(8);
        let a = store.insert(record(&m, Some("k")), m.clone()).unwrap();
        assert_eq!(a.revision, 0);
        match store.insert(record(&m, Some("k")), m.clone()) {
            Err(InsertError::KeyTaken { existing, fingerprint }) => {
                assert_eq!(existing, a.id);
                assert_eq!(fingerprint, [7; 32]);
            }
            other => panic!("{other:?}"),
        }
        let r = store.update(a.id, &mut |r| r.snapshot = 3).unwrap();
        assert_eq!((r.revision, r.snapshot), (1, 3));
        let now = SystemTime::now();
        finish(&store, a.id, now);
        assert!(store.expire(now).is_empty(), "not before its retention");
        assert_eq!(store.expire(now + Duration::from_secs(61)), vec![a.id]);
        assert!(store.get(a.id).is_none() && store.model(a.id).is_none());
        assert!(store.by_idempotency_key("k").is_none());
    }
}
