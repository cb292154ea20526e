//! Where job records live: the [`Persistence`] interface, the record index its implementations
//! share, and the in-memory implementation.
//!
//! A store keeps what a job *is* — its record (state, progress, settings, times, idempotency key),
//! the submission it was made from, and a finished job's final snapshot and results — and nothing
//! of what a running server holds for it (models, the latest snapshot, status channels,
//! cancellation): that is the [`live`](super::live) cache's. Two implementations exist:
//! [`MemoryStore`] keeps records only and forgets everything at exit; [`FileStore`] (`--data-dir`)
//! keeps everything in files.
//!
//! The methods are explicit operations, shaped so that a database can implement them: a job is
//! inserted with its submission (an idempotency key is unique, the capacity is checked in the same
//! step), state changes and progress are compare-and-set on the record's revision, results are
//! stored before the final state that lists them, and expiry is an operation any node may run.
//! In SQL terms: `insert` is one transaction (evict, `INSERT` with a unique key column, the
//! submission as a blob); `record_state`/`record_progress` are `UPDATE … WHERE revision = $expected`
//! (progress may be batched); `release` clears a lease; `queued` is what workers claim from with
//! `SELECT … FOR UPDATE SKIP LOCKED`; `put_results` and `final_snapshot` are blobs keyed by job.
//!
//! [`FileStore`]: super::disk::FileStore

use super::job::{
    Fingerprint, JobId, JobRecord, JobState, Results, SnapshotValues, Source, Transition, SHUTDOWN_REASON,
};
use crate::output::Format;
use crate::solver::Progress;
use async_trait::async_trait;
use axum::body::Bytes;
use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::SystemTime;
use thiserror::Error;

/// A store's failure to read or write, with the file (or table) and the cause.
#[derive(Debug, Error, PartialEq, Eq, Clone)]
#[error("{0}")]
pub struct StoreError(pub String);

#[derive(Debug, Error, PartialEq)]
pub enum InsertError {
    /// Every slot holds a queued or running job, or one not yet expired that cannot be evicted.
    #[error("the server holds {capacity} jobs, its limit, and none of them can be evicted")]
    Full { capacity: usize },
    /// As many jobs wait for a worker as the queue holds (a store shared by several processes
    /// bounds the queue itself).
    #[error("{capacity} jobs wait for a worker, the queue's limit")]
    QueueFull { capacity: usize },
    /// The idempotency key already names a job.
    #[error("the idempotency key is already used by job {existing}")]
    KeyTaken { existing: JobId, fingerprint: Fingerprint },
    #[error(transparent)]
    Storage(#[from] StoreError),
}

#[derive(Debug, Error)]
pub enum UpdateError {
    #[error("the job was deleted")]
    Gone,
    /// Another worker holds the job now (a shared store's lease ran out and the job was taken
    /// over, or settled): the caller no longer changes it.
    #[error("another worker holds the job now")]
    Lost,
    /// The record changed since the caller read it; this is its current version.
    #[error("the job changed meanwhile (now at revision {})", .0.revision)]
    Conflict(Arc<JobRecord>),
    #[error(transparent)]
    Storage(#[from] StoreError),
}

/// A new job in the store.
#[derive(Debug)]
pub struct Inserted {
    pub record: Arc<JobRecord>,
    /// Finished jobs deleted to make room (the first-finished first).
    pub evicted: Vec<JobId>,
}

/// How jobs are kept. Every method may wait on IO (a file, a database); none waits on another
/// request.
#[async_trait]
pub trait Persistence: Send + Sync {
    /// Adds a job with the submission it was made from (which a store that outlives the process
    /// keeps, to run the job again after a restart). At capacity the finished job that finished
    /// first is evicted; if no job is finished, the insert fails. An idempotency key names one job.
    async fn insert(&self, job: JobRecord, submission: Source) -> Result<Inserted, InsertError>;
    async fn get(&self, id: JobId) -> Result<Option<Arc<JobRecord>>, StoreError>;
    /// The job an idempotency key names, and the fingerprint of its submission.
    async fn find_key(&self, key: &str) -> Result<Option<(JobId, Fingerprint)>, StoreError>;
    /// Up to `limit` jobs (in `state`, if given), newest first.
    async fn list(&self, state: Option<JobState>, limit: usize) -> Result<Vec<Arc<JobRecord>>, StoreError>;
    /// Jobs per state, in [`JobState::ALL`] order.
    async fn count(&self) -> Result<[usize; JobState::ALL.len()], StoreError>;
    /// Jobs waiting for a worker, oldest first: at startup, those a previous process left unfinished
    /// (queued again as their next attempt).
    async fn queued(&self) -> Result<Vec<Arc<JobRecord>>, StoreError>;

    /// Records a state change, if the job is still at revision `expected`.
    async fn record_state(&self, id: JobId, expected: u64, change: Transition) -> Result<Arc<JobRecord>, UpdateError>;
    /// Records a running job's progress and latest snapshot version, if the job is still at revision
    /// `expected`. Progress is ephemeral: a store may keep it in memory only (a restart starts the job
    /// over anyway).
    async fn record_progress(
        &self,
        id: JobId,
        expected: u64,
        progress: Progress,
        snapshot: u64,
    ) -> Result<Arc<JobRecord>, UpdateError>;
    /// The server stops running a job that has not finished (shutdown). A store that outlives the
    /// process gives it back to the queue ([`Transition::Release`]); one that does not records it
    /// cancelled, since nothing will run it again.
    async fn release(&self, id: JobId, expected: u64, at: SystemTime) -> Result<Arc<JobRecord>, UpdateError>;

    /// Keeps a finished job's results; called before its final state is recorded. A store without
    /// storage for results keeps nothing (and [`result`](Self::result) then has nothing), and one
    /// that fails to keep them keeps the job unfinished, so that it is run again at the next start.
    async fn put_results(&self, id: JobId, results: &Results) -> Result<(), StoreError>;
    /// A finished job's kept output in `format`, byte for byte as first served.
    async fn result(&self, id: JobId, format: Format) -> Result<Option<Bytes>, StoreError>;
    /// A finished job's kept final snapshot (its values: the model is rebuilt from the submission).
    async fn final_snapshot(&self, id: JobId) -> Result<Option<SnapshotValues>, StoreError>;
    /// The submission a job was made from, if the store keeps it.
    async fn submission(&self, id: JobId) -> Result<Option<Source>, StoreError>;

    /// Deletes a job and everything stored with it.
    async fn remove(&self, id: JobId) -> Result<Option<Arc<JobRecord>>, StoreError>;
    /// Deletes every finished job whose expiry time has passed; returns their ids.
    async fn expire(&self, now: SystemTime) -> Result<Vec<JobId>, StoreError>;
    /// Whether the store can take new jobs; the reason if not.
    async fn health(&self) -> Result<(), StoreError>;
}

#[derive(Default)]
struct Inner {
    /// By id; UUIDv7 ids sort by creation, so iteration is oldest first.
    jobs: BTreeMap<JobId, Arc<JobRecord>>,
    keys: HashMap<String, (JobId, Fingerprint)>,
}

impl Inner {
    fn remove(&mut self, id: JobId) -> Option<Arc<JobRecord>> {
        let r = self.jobs.remove(&id)?;
        if let Some((key, _)) = &r.idempotency {
            self.keys.remove(key);
        }
        Some(r)
    }

    fn first_finished(&self) -> Option<JobId> {
        self.jobs.values().filter(|r| r.state.is_terminal()).min_by_key(|r| r.finished).map(|r| r.id)
    }
}

/// Job records in memory, behind one mutex that is only ever held for a map operation and an
/// `Arc` clone: the whole of [`MemoryStore`], and the index of the file store.
pub(crate) struct RecordIndex {
    capacity: usize,
    inner: Mutex<Inner>,
}

impl RecordIndex {
    pub(crate) fn new(capacity: usize) -> Self {
        RecordIndex { capacity, inner: Mutex::new(Inner::default()) }
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // Every change under the lock is one insert or remove: a poisoned lock is still consistent.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Refuses a key that names a job already.
    pub(crate) fn check_key(&self, job: &JobRecord) -> Result<(), InsertError> {
        match &job.idempotency {
            Some((key, _)) => match self.lock().keys.get(key) {
                Some(&(existing, fingerprint)) => Err(InsertError::KeyTaken { existing, fingerprint }),
                None => Ok(()),
            },
            None => Ok(()),
        }
    }

    /// Adds a job, evicting the first-finished jobs at capacity; `bounded: false` (jobs loaded at
    /// startup, which were accepted once already) skips the capacity check.
    pub(crate) fn add(&self, job: JobRecord, bounded: bool) -> Result<Inserted, InsertError> {
        self.check_key(&job)?;
        let mut g = self.lock();
        let mut evicted = Vec::new();
        if bounded && g.jobs.len() >= self.capacity {
            match g.first_finished() {
                Some(id) => {
                    g.remove(id);
                    evicted.push(id);
                }
                None => return Err(InsertError::Full { capacity: self.capacity }),
            }
        }
        let record = Arc::new(job);
        if let Some((key, fp)) = &record.idempotency {
            g.keys.insert(key.clone(), (record.id, *fp));
        }
        g.jobs.insert(record.id, record.clone());
        Ok(Inserted { record, evicted })
    }

    /// The first-finished job while more jobs are held than the capacity allows.
    pub(crate) fn over_capacity(&self) -> Option<JobId> {
        let g = self.lock();
        if g.jobs.len() <= self.capacity {
            return None;
        }
        g.first_finished()
    }

    pub(crate) fn get(&self, id: JobId) -> Option<Arc<JobRecord>> {
        self.lock().jobs.get(&id).cloned()
    }

    pub(crate) fn find_key(&self, key: &str) -> Option<(JobId, Fingerprint)> {
        self.lock().keys.get(key).copied()
    }

    pub(crate) fn list(&self, state: Option<JobState>, limit: usize) -> Vec<Arc<JobRecord>> {
        let g = self.lock();
        g.jobs.values().rev().filter(|r| state.is_none_or(|s| r.state == s)).take(limit).cloned().collect()
    }

    pub(crate) fn count(&self) -> [usize; JobState::ALL.len()] {
        let mut counts = [0; JobState::ALL.len()];
        for r in self.lock().jobs.values() {
            if let Some(i) = JobState::ALL.iter().position(|s| *s == r.state) {
                counts[i] += 1;
            }
        }
        counts
    }

    pub(crate) fn queued(&self) -> Vec<Arc<JobRecord>> {
        self.lock().jobs.values().filter(|r| r.state == JobState::Queued).cloned().collect()
    }

    /// Changes a record if it is at revision `expected`, bumping the revision.
    pub(crate) fn update(
        &self,
        id: JobId,
        expected: u64,
        change: impl FnOnce(&mut JobRecord),
    ) -> Result<Arc<JobRecord>, UpdateError> {
        let mut g = self.lock();
        let current = g.jobs.get_mut(&id).ok_or(UpdateError::Gone)?;
        if current.revision != expected {
            return Err(UpdateError::Conflict(current.clone()));
        }
        let mut r = (**current).clone();
        change(&mut r);
        r.revision = expected + 1;
        *current = Arc::new(r);
        Ok(current.clone())
    }

    pub(crate) fn remove(&self, id: JobId) -> Option<Arc<JobRecord>> {
        self.lock().remove(id)
    }

    /// Removes the finished jobs whose expiry has passed.
    pub(crate) fn expire(&self, now: SystemTime) -> Vec<JobId> {
        let mut g = self.lock();
        let due: Vec<JobId> = g.jobs.values().filter(|r| r.expires.is_some_and(|t| t <= now)).map(|r| r.id).collect();
        for &id in &due {
            g.remove(id);
        }
        due
    }
}

/// Records in memory only: nothing outlives the process, no submission or result is kept (views
/// are rendered from the live cache instead).
pub struct MemoryStore {
    index: RecordIndex,
}

impl MemoryStore {
    /// A store that holds at most `capacity` jobs.
    pub fn new(capacity: usize) -> Self {
        MemoryStore { index: RecordIndex::new(capacity) }
    }
}

#[async_trait]
impl Persistence for MemoryStore {
    async fn insert(&self, job: JobRecord, _submission: Source) -> Result<Inserted, InsertError> {
        self.index.add(job, true)
    }

    async fn get(&self, id: JobId) -> Result<Option<Arc<JobRecord>>, StoreError> {
        Ok(self.index.get(id))
    }

    async fn find_key(&self, key: &str) -> Result<Option<(JobId, Fingerprint)>, StoreError> {
        Ok(self.index.find_key(key))
    }

    async fn list(&self, state: Option<JobState>, limit: usize) -> Result<Vec<Arc<JobRecord>>, StoreError> {
        Ok(self.index.list(state, limit))
    }

    async fn count(&self) -> Result<[usize; JobState::ALL.len()], StoreError> {
        Ok(self.index.count())
    }

    async fn queued(&self) -> Result<Vec<Arc<JobRecord>>, StoreError> {
        Ok(self.index.queued())
    }

    async fn record_state(&self, id: JobId, expected: u64, change: Transition) -> Result<Arc<JobRecord>, UpdateError> {
        self.index.update(id, expected, |r| r.apply(&change))
    }

    async fn record_progress(
        &self,
        id: JobId,
        expected: u64,
        progress: Progress,
        snapshot: u64,
    ) -> Result<Arc<JobRecord>, UpdateError> {
        self.index.update(id, expected, |r| {
            r.progress = progress;
            r.snapshot = snapshot;
        })
    }

    async fn release(&self, id: JobId, expected: u64, at: SystemTime) -> Result<Arc<JobRecord>, UpdateError> {
        let cancelled =
            Transition::Finish { state: JobState::Cancelled, stop: None, reason: Some(SHUTDOWN_REASON.into()), at };
        self.index.update(id, expected, |r| r.apply(&cancelled))
    }

    async fn put_results(&self, _id: JobId, _results: &Results) -> Result<(), StoreError> {
        Ok(())
    }

    async fn result(&self, _id: JobId, _format: Format) -> Result<Option<Bytes>, StoreError> {
        Ok(None)
    }

    async fn final_snapshot(&self, _id: JobId) -> Result<Option<SnapshotValues>, StoreError> {
        Ok(None)
    }

    async fn submission(&self, _id: JobId) -> Result<Option<Source>, StoreError> {
        Ok(None)
    }

    async fn remove(&self, id: JobId) -> Result<Option<Arc<JobRecord>>, StoreError> {
        Ok(self.index.remove(id))
    }

    async fn expire(&self, now: SystemTime) -> Result<Vec<JobId>, StoreError> {
        Ok(self.index.expire(now))
    }

    async fn health(&self) -> Result<(), StoreError> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::job::{SceneSummary, SourceKind};
    use crate::settings::Settings;
    use std::time::Duration;

    pub(crate) fn record(key: Option<&str>) -> JobRecord {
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

    pub(crate) fn source() -> Source {
        Source { kind: SourceKind::Gltf, file: "s.gltf".into(), scene: Bytes::from_static(b"{}"), parts: Vec::new() }
    }

    async fn finish(store: &MemoryStore, id: JobId, at: SystemTime) {
        let r = store.get(id).await.unwrap().unwrap();
        let t = Transition::Finish { state: JobState::Converged, stop: None, reason: None, at };
        store.record_state(id, r.revision, t).await.unwrap();
    }

    #[tokio::test]
    async fn full_stores_evict_the_first_finished_job_and_refuse_when_none_is() {
        let store = MemoryStore::new(2);
        let a = store.insert(record(None), source()).await.unwrap().record.id;
        let b = store.insert(record(Some("k")), source()).await.unwrap().record.id;
        let e = store.insert(record(None), source()).await.unwrap_err();
        assert_eq!(e, InsertError::Full { capacity: 2 });
        let now = SystemTime::now();
        finish(&store, b, now).await;
        finish(&store, a, now + Duration::from_secs(1)).await;
        let c = store.insert(record(None), source()).await.unwrap();
        assert_eq!(c.evicted, vec![b], "b finished first and goes first");
        assert!(store.find_key("k").await.unwrap().is_none(), "its key goes with it");
        let ids: Vec<JobId> = store.list(None, 10).await.unwrap().iter().map(|r| r.id).collect();
        assert_eq!(ids, vec![c.record.id, a], "newest first");
    }

    #[tokio::test]
    async fn keys_are_unique_revisions_are_checked_and_expiry_removes_jobs() {
        let store = MemoryStore::new(8);
        let a = store.insert(record(Some("k")), source()).await.unwrap().record;
        assert_eq!(a.revision, 0);
        match store.insert(record(Some("k")), source()).await {
            Err(InsertError::KeyTaken { existing, fingerprint }) => {
                assert_eq!((existing, fingerprint), (a.id, [7; 32]))
            }
            other => panic!("{other:?}"),
        }
        let p = Progress { shots: 3, unshot_fraction: 0.5, elapsed: Duration::ZERO, elements: 1 };
        let r = store.record_progress(a.id, 0, p, 3).await.unwrap();
        assert_eq!((r.revision, r.snapshot), (1, 3));
        match store.record_progress(a.id, 0, p, 4).await {
            Err(UpdateError::Conflict(current)) => assert_eq!(current.revision, 1),
            other => panic!("a stale revision must conflict: {other:?}"),
        }
        let now = SystemTime::now();
        finish(&store, a.id, now).await;
        assert!(store.expire(now).await.unwrap().is_empty(), "not before its retention");
        assert_eq!(store.expire(now + Duration::from_secs(61)).await.unwrap(), vec![a.id]);
        assert!(store.get(a.id).await.unwrap().is_none());
        assert!(store.find_key("k").await.unwrap().is_none());
    }

    #[tokio::test]
    async fn a_memory_store_cancels_what_it_is_given_back() {
        let store = MemoryStore::new(8);
        let a = store.insert(record(None), source()).await.unwrap().record;
        let r = store.release(a.id, a.revision, SystemTime::now()).await.unwrap();
        assert_eq!((r.state, r.reason.as_deref()), (JobState::Cancelled, Some(SHUTDOWN_REASON)));
    }
}
