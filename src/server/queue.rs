//! A queue that several processes share (`--database`): jobs are claimed from it rather than
//! queued in one process, each claim is a lease that the claiming worker renews, and a job whose
//! lease runs out is claimed again by another worker. The [`JobQueue`] interface is what the
//! manager needs of such a queue; [`Feed`] follows jobs that another process runs, for event
//! streams and polling on any node.
//!
//! Exactly-once finishing rests on the store's writes being fenced: a worker's progress, results
//! and final state are written only while it holds the job's lease (the store checks the holder
//! and the revision in the same statement), so a worker that lost its lease — paused, cut off, or
//! presumed dead — can never finish a job that another worker has taken over.

use super::job::{JobId, JobRecord, SnapshotValues};
use super::store::{Persistence, StoreError};
use async_trait::async_trait;
use axum::body::Bytes;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::sync::{broadcast, watch};

/// What the queue tells every process that listens.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QueueEvent {
    /// A job may be waiting to be claimed.
    Work,
    /// A job's record changed (or the job was deleted).
    Changed(JobId),
    /// Whoever runs this job should stop it (a cancel request, or the job was deleted).
    Cancel(JobId),
    /// The connection that brings events was lost and is back: events may have been missed, so
    /// whatever is followed is read again.
    Resync,
}

/// A lease as its holder renews it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lease {
    /// Still this worker's, until the lease period from now; `cancel`: a client asked it to stop.
    Held { cancel: bool },
    /// Another worker took the job over, or it finished or was deleted meanwhile.
    Lost,
}

/// How a cancel request was taken.
#[derive(Clone, Debug)]
pub struct CancelRequest {
    /// The job's record after the request (a queued job is cancelled at once).
    pub record: Arc<JobRecord>,
    /// Whether the job was still queued or running.
    pub was_live: bool,
}

/// What queue maintenance did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Maintenance {
    /// Jobs whose lease ran out too often, failed with the reason.
    pub failed: Vec<JobId>,
    /// Jobs whose lease ran out after a cancel request, recorded cancelled.
    pub cancelled: Vec<JobId>,
    /// Jobs whose lease ran out, queued again for another worker.
    pub requeued: Vec<JobId>,
}

/// A job queue shared by processes. Every method may wait on the database; none waits on a
/// running job.
#[async_trait]
pub trait JobQueue: Send + Sync {
    /// This process's name as a lease holder.
    fn node(&self) -> &str;
    /// Takes the oldest job waiting — queued, or running under a lease that ran out — for this
    /// node until `lease` from now, as running (its next attempt, if it ran before). `None`: nothing
    /// to take.
    async fn claim(&self, lease: Duration) -> Result<Option<Arc<JobRecord>>, StoreError>;
    /// Extends this node's lease on a job to `lease` from now.
    async fn renew(&self, id: JobId, lease: Duration) -> Result<Lease, StoreError>;
    /// Asks whoever runs a job to stop; a job nobody has claimed yet is cancelled at once.
    async fn request_cancel(&self, id: JobId) -> Result<Option<CancelRequest>, StoreError>;
    /// Keeps the latest snapshot of a running job this node holds: its values and its default
    /// image (a PNG), for every node to show.
    async fn put_snapshot(&self, id: JobId, values: &SnapshotValues, image: Bytes) -> Result<(), StoreError>;
    /// The snapshot version a running job's stored snapshot has, for its current attempt.
    async fn snapshot_version(&self, id: JobId) -> Result<Option<u64>, StoreError>;
    /// The stored snapshot's default image, and its version.
    async fn snapshot_image(&self, id: JobId) -> Result<Option<(u64, Bytes)>, StoreError>;
    /// The stored snapshot's values.
    async fn snapshot_values(&self, id: JobId) -> Result<Option<SnapshotValues>, StoreError>;
    /// Settles jobs whose lease ran out: failed past `max_lost` lost leases, cancelled if asked to,
    /// queued again otherwise. Runs on one node at a time (the others' calls do nothing).
    async fn maintain(&self, max_lost: u32) -> Result<Maintenance, StoreError>;
    /// Events from every process, as they come.
    fn events(&self) -> broadcast::Receiver<QueueEvent>;
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // Every change under this lock is one map operation: a poisoned lock is still consistent.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Follows jobs that may run in another process: one `watch` channel per followed job, fed by the
/// queue's [`QueueEvent::Changed`] events (each read again from the store), closed once the job
/// has finished or is gone, which ends its event streams as a local job's would.
pub struct Feed {
    store: Arc<dyn Persistence>,
    followed: Mutex<HashMap<JobId, watch::Sender<Arc<JobRecord>>>>,
}

impl Feed {
    /// A feed over `store`; [`run`](Self::run) it with the queue's events.
    pub fn new(store: Arc<dyn Persistence>) -> Arc<Feed> {
        Arc::new(Feed { store, followed: Mutex::new(HashMap::new()) })
    }

    /// The job's record and a receiver of it as it changes; no receiver if the job has finished
    /// (its record is final); `None` if there is no such job.
    pub async fn follow(
        &self,
        id: JobId,
    ) -> Result<Option<(Arc<JobRecord>, Option<watch::Receiver<Arc<JobRecord>>>)>, StoreError> {
        let Some(current) = self.store.get(id).await? else { return Ok(None) };
        if current.state.is_terminal() {
            return Ok(Some((current, None)));
        }
        let rx = {
            let mut followed = lock(&self.followed);
            let tx = followed.entry(id).or_insert_with(|| watch::channel(current.clone()).0);
            tx.send_if_modified(|r| newer(r, &current));
            tx.subscribe()
        };
        // A change between the read and the subscription sent its event to nobody: read again.
        self.refresh(id).await;
        Ok(Some((current, Some(rx))))
    }

    /// Reads one job again and passes it on; drops its channel when it is final, gone, or no
    /// longer followed.
    async fn refresh(&self, id: JobId) {
        let watched = lock(&self.followed).get(&id).is_some_and(|tx| tx.receiver_count() > 0);
        if !watched {
            lock(&self.followed).remove(&id);
            return;
        }
        let read = match self.store.get(id).await {
            Ok(r) => r,
            Err(e) => {
                // The next event or resync reads it again.
                tracing::warn!(job = %id, error = %e, "cannot read a followed job");
                return;
            }
        };
        let mut followed = lock(&self.followed);
        let Some(tx) = followed.get(&id) else { return };
        match read {
            Some(r) => {
                let done = r.state.is_terminal();
                tx.send_if_modified(|cur| newer(cur, &r));
                if done {
                    followed.remove(&id);
                }
            }
            None => {
                followed.remove(&id);
            }
        }
    }

    /// Passes every change on until `events` closes.
    pub async fn run(self: Arc<Self>, mut events: broadcast::Receiver<QueueEvent>) {
        loop {
            match events.recv().await {
                Ok(QueueEvent::Changed(id)) => self.refresh(id).await,
                Ok(QueueEvent::Resync) | Err(broadcast::error::RecvError::Lagged(_)) => {
                    let ids: Vec<JobId> = lock(&self.followed).keys().copied().collect();
                    for id in ids {
                        self.refresh(id).await;
                    }
                }
                Ok(_) => {}
                Err(broadcast::error::RecvError::Closed) => return,
            }
        }
    }

    /// Jobs followed now (for tests).
    pub fn len(&self) -> usize {
        lock(&self.followed).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Replaces `cur` with `new` if `new` is a later version of the job; whether it did.
fn newer(cur: &mut Arc<JobRecord>, new: &Arc<JobRecord>) -> bool {
    if new.revision > cur.revision {
        *cur = new.clone();
        true
    } else {
        false
    }
}
