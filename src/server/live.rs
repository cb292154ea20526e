//! What a running server holds for its jobs beyond their records: the meshed scene (the model,
//! needed to render new views), the latest snapshot, and for a job that is queued or running its
//! cancellation token and status channel. Plain memory, gone at exit; the store keeps what must
//! outlive the process.
//!
//! Locks here are held for one map operation or an `Arc` clone, except a job's restore lock,
//! which is held while that one job's model is rebuilt (an async lock: other jobs, and every
//! other request, go on meanwhile).

use super::job::{JobId, JobRecord, Snapshot};
use crate::pipeline::Prepared;
use std::collections::HashMap;
use std::future::Future;
use std::sync::{Arc, Mutex, MutexGuard};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // Every change under these locks is one assignment or map operation: a poisoned lock is still
    // consistent.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// How a queued or running job is followed and stopped.
#[derive(Clone)]
pub struct Following {
    pub cancel: CancellationToken,
    pub status: watch::Receiver<Arc<JobRecord>>,
}

/// One job's live state.
#[derive(Default)]
pub struct LiveJob {
    model: Mutex<Option<Arc<Prepared>>>,
    snapshot: Mutex<Option<Arc<Snapshot>>>,
    following: Mutex<Option<Following>>,
    /// Held while this job's model or snapshot is restored from the store, so it is done once.
    restore: tokio::sync::Mutex<()>,
}

impl LiveJob {
    pub fn model(&self) -> Option<Arc<Prepared>> {
        lock(&self.model).clone()
    }

    pub fn set_model(&self, model: Arc<Prepared>) {
        *lock(&self.model) = Some(model);
    }

    pub fn snapshot(&self) -> Option<Arc<Snapshot>> {
        lock(&self.snapshot).clone()
    }

    pub fn set_snapshot(&self, snapshot: Arc<Snapshot>) {
        *lock(&self.snapshot) = Some(snapshot);
    }

    pub fn following(&self) -> Option<Following> {
        lock(&self.following).clone()
    }

    pub fn follow(&self, following: Option<Following>) {
        *lock(&self.following) = following;
    }

    /// The model, or the one `build` makes, made once however many callers ask at a time; a
    /// failed build leaves the next caller to try again.
    pub async fn model_or<E, F>(&self, build: impl FnOnce() -> F) -> Result<Arc<Prepared>, E>
    where
        F: Future<Output = Result<Prepared, E>>,
    {
        if let Some(m) = self.model() {
            return Ok(m);
        }
        let _once = self.restore.lock().await;
        if let Some(m) = self.model() {
            return Ok(m);
        }
        let model = Arc::new(build().await?);
        self.set_model(model.clone());
        Ok(model)
    }

    /// The latest snapshot, or the one `load` finds (under the same once-only lock as the model).
    pub async fn snapshot_or<E, F>(&self, load: impl FnOnce() -> F) -> Result<Arc<Snapshot>, E>
    where
        F: Future<Output = Result<Arc<Snapshot>, E>>,
    {
        if let Some(s) = self.snapshot() {
            return Ok(s);
        }
        let _once = self.restore.lock().await;
        if let Some(s) = self.snapshot() {
            return Ok(s);
        }
        let snap = load().await?;
        self.set_snapshot(snap.clone());
        Ok(snap)
    }
}

/// Every job's live state, by id.
#[derive(Default)]
pub struct LiveCache {
    jobs: Mutex<HashMap<JobId, Arc<LiveJob>>>,
}

impl LiveCache {
    pub fn new() -> Self {
        LiveCache::default()
    }

    pub fn get(&self, id: JobId) -> Option<Arc<LiveJob>> {
        lock(&self.jobs).get(&id).cloned()
    }

    /// The job's entry, made empty if it has none (a job a restarted server loaded from its store).
    /// Call only for a job the store holds, and [`remove`](Self::remove) after the store deletes it.
    pub fn entry(&self, id: JobId) -> Arc<LiveJob> {
        lock(&self.jobs).entry(id).or_default().clone()
    }

    /// Forgets a job; its model and snapshot are freed when the last request using them ends.
    pub fn remove(&self, id: JobId) {
        let gone = lock(&self.jobs).remove(&id);
        // Freeing a large mesh takes a while: not under the lock.
        drop(gone);
    }

    /// Forgets every job in `ids`.
    pub fn remove_all(&self, ids: &[JobId]) {
        for &id in ids {
            self.remove(id);
        }
    }

    /// Jobs held (for tests and metrics).
    pub fn len(&self) -> usize {
        lock(&self.jobs).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
