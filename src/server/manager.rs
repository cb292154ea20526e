//! The job manager: admission, the bounded queue, the solver pool, cancellation and expiry.
//!
//! Each accepted job gets a small async *driver* task. The driver waits (FIFO) for one of
//! `workers` permits, starts the solve on the dedicated rayon pool, relays the solver's snapshots
//! into the store and the job's status channel, and records how the job ended. The solve itself
//! never touches the store, a lock a handler takes, or the async runtime: it only swaps snapshots
//! into a `watch` channel.
//!
//! Admission is one counter of active (queued or running) jobs, refused at `queue + workers`, so a
//! full server answers 503 at once instead of queueing without bound.
//!
//! The store hears of every state change and progress step, and a job that ends stores its results
//! (its default view in every output format, which also fill the image cache) before its final
//! state. Jobs that shutdown interrupts are given back to the store ([`Persistence::release`]): one
//! that outlives the process runs them again at the next start ([`Manager::requeue`]), their model
//! rebuilt from the kept submission when a worker takes them. The live machinery — cancellation
//! tokens, status channels, models, snapshots — is the [`LiveCache`]'s.
//!
//! With a queue that several processes share ([`JobQueue`], `--database`), a submission is only
//! inserted: no driver starts for it here. Each process that solves runs a claim loop instead —
//! a free permit first, then the oldest waiting job from the queue — and drives what it claims as
//! above, renewing the job's lease meanwhile. A cancel request goes through the queue to whichever
//! process runs the job; a worker whose lease is lost stops the solve and records nothing, since
//! the job is another worker's now.

use super::config::Config;
use super::error::ApiError;
use super::images::Renderer;
use super::images::Variant;
use super::job::{Fingerprint, JobId, JobRecord, JobState, Snapshot, Source, Transition};
use super::live::{Following, LiveCache, LiveJob};
use super::metrics::{Metrics, StateLabel};
use super::queue::{Feed, JobQueue, Lease, QueueEvent};
use super::solve;
use super::store::{InsertError, Persistence, StoreError, UpdateError};
use super::upload;
use crate::cancel::CancelToken;
use crate::pipeline::Prepared;
use crate::solver::StopReason;
use std::future::Future;
use std::panic::AssertUnwindSafe;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll, Waker};
use std::time::{Duration, Instant, SystemTime};
use tokio::sync::{broadcast, oneshot, watch, AcquireError, Notify, OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;
use tokio_util::task::{AbortOnDropHandle, TaskTracker};
use tracing::Instrument;

/// How a submission was taken.
pub enum Submitted {
    /// A new job, queued.
    New(Arc<JobRecord>),
    /// The same Idempotency-Key and request as an earlier job: that job.
    Replayed(Arc<JobRecord>),
}

pub struct Manager {
    config: Arc<Config>,
    store: Arc<dyn Persistence>,
    live: Arc<LiveCache>,
    metrics: Arc<Metrics>,
    pool: rayon::ThreadPool,
    /// Renders a finished job's results.
    renderer: Arc<Renderer>,
    /// Bounds imports (a requeued job's model is rebuilt under it).
    imports: Arc<Semaphore>,
    /// One permit per job that may solve at once; tokio's semaphore is fair, so the queue is FIFO.
    slots: Arc<Semaphore>,
    /// Jobs queued or running.
    active: AtomicUsize,
    running: AtomicUsize,
    /// The server-wide shutdown token; every job's token is a child of it.
    shutdown: CancellationToken,
    draining: AtomicBool,
    tracker: TaskTracker,
    /// The queue shared with other processes, if jobs are claimed from one.
    shared: Option<SharedQueue>,
}

/// How a manager takes part in a queue that several processes share.
struct SharedQueue {
    queue: Arc<dyn JobQueue>,
    /// Follows jobs that other processes run.
    feed: Arc<Feed>,
    /// Wakes the claim loop: work may be waiting.
    wake: Notify,
}

/// Longest wait between two claim attempts while no notification comes (a lost notification
/// costs at most this).
const CLAIM_POLL: Duration = Duration::from_secs(2);
/// Pause after a failed claim, renewal or write to a shared queue before trying again.
const SHARED_RETRY: Duration = Duration::from_millis(500);

type Acquire = Pin<Box<dyn Future<Output = Result<OwnedSemaphorePermit, AcquireError>> + Send>>;

/// A job's place in the queue for a worker permit: the permit itself, or a waiter already queued.
enum Slot {
    Ready(Result<OwnedSemaphorePermit, AcquireError>),
    Waiting(Acquire),
}

impl Slot {
    async fn wait(self) -> Result<OwnedSemaphorePermit, AcquireError> {
        match self {
            Slot::Ready(p) => p,
            Slot::Waiting(acquire) => acquire.await,
        }
    }
}

/// What the whole server shares with the manager.
pub struct Parts {
    pub config: Arc<Config>,
    pub store: Arc<dyn Persistence>,
    pub live: Arc<LiveCache>,
    pub metrics: Arc<Metrics>,
    pub renderer: Arc<Renderer>,
    pub imports: Arc<Semaphore>,
    pub shutdown: CancellationToken,
    /// A queue shared with other processes (`store` is then its store too): jobs are claimed from
    /// it, not queued here.
    pub queue: Option<Arc<dyn JobQueue>>,
}

/// How a job's solve ended, before it is recorded.
enum Outcome {
    /// The solver returned its last snapshot.
    Solved(Arc<Snapshot>),
    /// Cancelled before the solve started.
    Cancelled,
    /// The job could not run; the reason is for the client.
    Failed(String),
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".to_owned())
}

impl Manager {
    pub fn new(parts: Parts) -> Result<Arc<Manager>, String> {
        let Parts { config, store, live, metrics, renderer, imports, shutdown, queue } = parts;
        let shared = queue.map(|queue| SharedQueue { queue, feed: Feed::new(store.clone()), wake: Notify::new() });
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(config.workers)
            .thread_name(|i| format!("hemirad-solve-{i}"))
            // Jobs catch their own panics; this only logs one that escapes a `spawn` regardless,
            // which rayon would otherwise turn into an abort.
            .panic_handler(|p| tracing::error!(panic = %panic_message(&*p), "a solver thread panicked"))
            .build()
            .map_err(|e| format!("cannot start the solver threads: {e}"))?;
        Ok(Arc::new(Manager {
            slots: Arc::new(Semaphore::new(config.workers)),
            config,
            store,
            live,
            metrics,
            pool,
            renderer,
            imports,
            active: AtomicUsize::new(0),
            running: AtomicUsize::new(0),
            shutdown,
            draining: AtomicBool::new(false),
            tracker: TaskTracker::new(),
            shared,
        }))
    }

    /// Most jobs that may be queued or running at once.
    fn capacity(&self) -> usize {
        self.config.queue + self.config.workers
    }

    /// The queue shared with other processes, if jobs are claimed from one.
    pub fn shared_queue(&self) -> Option<&Arc<dyn JobQueue>> {
        self.shared.as_ref().map(|s| &s.queue)
    }

    pub fn running(&self) -> usize {
        self.running.load(Ordering::SeqCst)
    }

    /// Jobs waiting for a worker.
    pub fn queued(&self) -> usize {
        self.active.load(Ordering::SeqCst).saturating_sub(self.running())
    }

    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    /// Whether a submission would be admitted now.
    pub fn has_room(&self) -> bool {
        self.active.load(Ordering::SeqCst) < self.capacity()
    }

    /// Queues a job. `fingerprint` identifies the request for `Idempotency-Key` replays;
    /// `submission` is what the job was made from, which a store that outlives the process keeps.
    pub async fn submit(
        self: &Arc<Self>,
        record: JobRecord,
        model: Arc<Prepared>,
        fingerprint: Option<Fingerprint>,
        submission: Source,
    ) -> Result<Submitted, ApiError> {
        if self.is_draining() {
            return Err(ApiError::Draining);
        }
        if self.shared.is_some() {
            // The queue is the database's: whichever process claims the job rebuilds its model.
            drop(model);
            let inserted = match self.store.insert(record, submission).await {
                Ok(i) => i,
                Err(e) => return self.refused(e, fingerprint).await,
            };
            self.live.remove_all(&inserted.evicted);
            self.metrics.submitted.inc();
            tracing::info!(job = %inserted.record.id, "job queued in the database");
            return Ok(Submitted::New(inserted.record));
        }
        let cap = self.capacity();
        if self.active.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| (n < cap).then_some(n + 1)).is_err() {
            self.metrics.rejected_full.inc();
            return Err(self.queue_full());
        }
        let id = record.id;
        let inserted = match self.store.insert(record, submission).await {
            Ok(i) => i,
            Err(e) => {
                self.active.fetch_sub(1, Ordering::SeqCst);
                return self.refused(e, fingerprint).await;
            }
        };
        self.live.remove_all(&inserted.evicted);
        self.metrics.submitted.inc();
        let live = self.live.entry(id);
        live.set_model(model);
        self.start_driver(inserted.record.clone(), live, None);
        tracing::info!(job = %id, "job queued");
        Ok(Submitted::New(inserted.record))
    }

    pub fn queue_full(&self) -> ApiError {
        ApiError::QueueFull { capacity: self.config.queue, retry_after: self.config.retry_after }
    }

    /// The answer to a submission the store refused.
    async fn refused(&self, e: InsertError, fingerprint: Option<Fingerprint>) -> Result<Submitted, ApiError> {
        match e {
            InsertError::KeyTaken { existing, fingerprint: theirs } if Some(theirs) == fingerprint => self
                .store
                .get(existing)
                .await?
                .map(Submitted::Replayed)
                .ok_or_else(|| ApiError::NoSuchJob(existing.to_string())),
            InsertError::KeyTaken { existing, .. } => {
                Err(ApiError::IdempotencyMismatch { existing: existing.to_string() })
            }
            InsertError::Full { capacity } => {
                self.metrics.rejected_full.inc();
                Err(ApiError::StoreFull { capacity, retry_after: self.config.retry_after })
            }
            InsertError::QueueFull { .. } => {
                self.metrics.rejected_full.inc();
                Err(self.queue_full())
            }
            InsertError::Storage(e) => {
                self.metrics.storage_errors.inc();
                Err(ApiError::Storage { cause: e.0, retry_after: self.config.retry_after })
            }
        }
    }

    /// Queues again the jobs the store holds as queued at startup (those a previous process left
    /// unfinished), oldest first. They were accepted once, so they are admitted even beyond the
    /// queue's capacity.
    pub fn requeue(self: &Arc<Self>, jobs: Vec<Arc<JobRecord>>) {
        for record in jobs {
            self.active.fetch_add(1, Ordering::SeqCst);
            self.metrics.requeued.inc();
            tracing::info!(job = %record.id, attempt = record.attempt, "job queued again after a restart");
            let live = self.live.entry(record.id);
            self.start_driver(record, live, None);
        }
    }

    /// Follows a stored job with a driver task; a job without a model gets one rebuilt when it
    /// starts. Jobs get their worker in the order of these calls. `claimed`: the permit of a job
    /// claimed from the shared queue (running already, under this process's lease).
    fn start_driver(
        self: &Arc<Self>,
        record: Arc<JobRecord>,
        live: Arc<LiveJob>,
        claimed: Option<OwnedSemaphorePermit>,
    ) {
        let id = record.id;
        let (status_tx, status_rx) = watch::channel(record);
        let token = self.shutdown.child_token();
        live.follow(Some(Following { cancel: token.clone(), status: status_rx }));
        let is_claimed = claimed.is_some();
        let permit = match claimed {
            Some(p) => Slot::Ready(Ok(p)),
            None => {
                // Take a place in the semaphore's FIFO now, not when the task first runs (tasks
                // spawned together start in any order): the first poll of `acquire_owned` enqueues
                // the waiter, and the task's own polls then wait for it (a boxed future may move
                // after being polled).
                let mut acquire: Acquire = Box::pin(self.slots.clone().acquire_owned());
                match acquire.as_mut().poll(&mut Context::from_waker(Waker::noop())) {
                    Poll::Ready(p) => Slot::Ready(p),
                    Poll::Pending => Slot::Waiting(acquire),
                }
            }
        };
        let span = tracing::info_span!("job", id = %id);
        let this = self.clone();
        let lost = CancellationToken::new();
        let heartbeat = is_claimed.then(|| self.heartbeat(id, token.clone(), lost.clone()));
        let job = Job { id, live, token, status: status_tx, claimed: is_claimed, lost, stored: Default::default() };
        self.tracker.spawn(
            async move {
                this.drive(job, permit).await;
                drop(heartbeat);
            }
            .instrument(span),
        );
    }

    /// Renews a claimed job's lease until dropped: a cancel request cancels `token`; a lost lease
    /// cancels both. While the database does not answer the solve goes on (its reports resume when
    /// it is back).
    fn heartbeat(&self, id: JobId, token: CancellationToken, lost: CancellationToken) -> AbortOnDropHandle<()> {
        let Some(shared) = &self.shared else { return AbortOnDropHandle::new(tokio::spawn(async {})) };
        let queue = shared.queue.clone();
        let lease = self.config.lease;
        let period = lease / 4;
        AbortOnDropHandle::new(tokio::spawn(
            async move {
                let mut failing = false;
                loop {
                    tokio::time::sleep(period).await;
                    match queue.renew(id, lease).await {
                        Ok(Lease::Held { cancel }) => {
                            if failing {
                                tracing::info!("the job's lease is renewed again");
                                failing = false;
                            }
                            if cancel {
                                token.cancel();
                            }
                        }
                        Ok(Lease::Lost) => {
                            tracing::warn!("the job's lease was lost (another worker takes it over); stopping it here");
                            lost.cancel();
                            token.cancel();
                            return;
                        }
                        Err(e) => {
                            if !failing {
                                tracing::warn!(error = %e, "cannot renew the job's lease; solving on");
                                failing = true;
                            }
                        }
                    }
                }
            }
            .instrument(tracing::Span::current()),
        ))
    }

    /// Claims jobs from the shared queue while this process has a free worker, until shutdown.
    pub async fn claim_until_shutdown(self: Arc<Self>) {
        let Some(shared) = &self.shared else { return };
        let mut failing = false;
        loop {
            let permit = tokio::select! {
                _ = self.shutdown.cancelled() => return,
                p = self.slots.clone().acquire_owned() => match p { Ok(p) => p, Err(_) => return },
            };
            if self.is_draining() {
                return;
            }
            match shared.queue.claim(self.config.lease).await {
                Ok(Some(record)) => {
                    if failing {
                        tracing::info!("claiming jobs again");
                        failing = false;
                    }
                    self.active.fetch_add(1, Ordering::SeqCst);
                    tracing::info!(job = %record.id, attempt = record.attempt, "job claimed");
                    // A fresh entry: nothing of an earlier attempt that this process showed stays.
                    self.live.remove(record.id);
                    let live = self.live.entry(record.id);
                    self.start_driver(record, live, Some(permit));
                    continue;
                }
                Ok(None) => {
                    drop(permit);
                    tokio::select! {
                        _ = self.shutdown.cancelled() => return,
                        _ = shared.wake.notified() => {}
                        _ = tokio::time::sleep(CLAIM_POLL) => {}
                    }
                }
                Err(e) => {
                    drop(permit);
                    if !failing {
                        tracing::warn!(error = %e, "cannot claim jobs; trying again");
                        failing = true;
                    }
                    tokio::select! {
                        _ = self.shutdown.cancelled() => return,
                        _ = tokio::time::sleep(SHARED_RETRY) => {}
                    }
                }
            }
        }
    }

    /// Acts on the shared queue's events until shutdown: wakes the claim loop, stops the jobs
    /// this process runs that a client cancelled or deleted, and feeds event streams.
    pub async fn listen_until_shutdown(self: Arc<Self>) {
        let Some(shared) = &self.shared else { return };
        tokio::spawn(shared.feed.clone().run(shared.queue.events()));
        let mut events = shared.queue.events();
        loop {
            let event = tokio::select! {
                _ = self.shutdown.cancelled() => return,
                e = events.recv() => e,
            };
            match event {
                Ok(QueueEvent::Work) | Ok(QueueEvent::Resync) | Err(broadcast::error::RecvError::Lagged(_)) => {
                    shared.wake.notify_one()
                }
                Ok(QueueEvent::Cancel(id)) => {
                    if let Some(f) = self.live.get(id).and_then(|l| l.following()) {
                        f.cancel.cancel();
                    }
                }
                Ok(QueueEvent::Changed(_)) => {}
                Err(broadcast::error::RecvError::Closed) => return,
            }
        }
    }

    /// Settles jobs whose lease ran out (one process at a time does it), until shutdown.
    pub async fn maintain_until_shutdown(self: Arc<Self>) {
        let Some(shared) = &self.shared else { return };
        let period = (self.config.lease / 4).max(Duration::from_millis(100));
        loop {
            tokio::select! {
                _ = self.shutdown.cancelled() => return,
                _ = tokio::time::sleep(period) => {}
            }
            match shared.queue.maintain(self.config.max_attempts).await {
                Ok(m) => {
                    for id in &m.requeued {
                        tracing::warn!(job = %id, "a job's lease ran out; queued again");
                    }
                    for id in &m.failed {
                        tracing::error!(job = %id, "a job's lease ran out too often; it failed");
                    }
                    for id in &m.cancelled {
                        tracing::info!(job = %id, "a cancelled job's lease ran out; recorded cancelled");
                    }
                }
                Err(e) => tracing::debug!(error = %e, "cannot look for jobs whose lease ran out"),
            }
        }
    }

    /// Asks a queued or running job to stop. Returns the job as stored and whether it was still
    /// live (a finished job is left as it is: cancelling is idempotent).
    pub async fn cancel(&self, id: JobId) -> Result<Option<(Arc<JobRecord>, bool)>, ApiError> {
        let following = self.live.get(id).and_then(|l| l.following());
        if let Some(f) = &following {
            f.cancel.cancel();
        }
        if let Some(shared) = &self.shared {
            let asked = shared.queue.request_cancel(id).await?;
            return Ok(asked.map(|a| (a.record, a.was_live)));
        }
        Ok(self.store.get(id).await?.map(|r| (r, following.is_some())))
    }

    /// Cancels a job if needed and deletes it with its results.
    pub async fn delete(&self, id: JobId) -> Result<bool, ApiError> {
        if let Some(f) = self.live.get(id).and_then(|l| l.following()) {
            f.cancel.cancel();
        }
        let removed = self.store.remove(id).await?;
        self.live.remove(id);
        Ok(removed.is_some())
    }

    /// The job's record now and a receiver of it as it changes; no receiver once the job has
    /// finished (its stored record is then final); `None` if there is no such job.
    pub async fn follow(
        &self,
        id: JobId,
    ) -> Result<Option<(Arc<JobRecord>, Option<watch::Receiver<Arc<JobRecord>>>)>, StoreError> {
        // Subscribe first, then read the record: a change in between is then not missed.
        let local = self.live.get(id).and_then(|l| l.following()).map(|f| f.status);
        if local.is_none() {
            if let Some(shared) = &self.shared {
                return shared.feed.follow(id).await;
            }
        }
        Ok(self.store.get(id).await?.map(|r| (r, local)))
    }

    /// Stops admitting jobs and cancels every queued and running one.
    pub fn begin_shutdown(&self) {
        self.draining.store(true, Ordering::SeqCst);
        self.shutdown.cancel();
    }

    /// Waits until every driver has recorded how its job ended.
    pub async fn wait_idle(&self) {
        self.tracker.close();
        self.tracker.wait().await;
    }

    /// Starts the tasks that run until shutdown: expiry, and with a shared queue its events, its
    /// maintenance and (if this process solves) the claim loop.
    pub fn start_background(self: Arc<Self>, solve: bool) {
        tokio::spawn(self.clone().sweep_until_shutdown());
        if self.shared.is_some() {
            tokio::spawn(self.clone().listen_until_shutdown());
            tokio::spawn(self.clone().maintain_until_shutdown());
            if solve {
                tokio::spawn(self.claim_until_shutdown());
            }
        }
    }

    /// Deletes expired jobs until shutdown.
    pub async fn sweep_until_shutdown(self: Arc<Self>) {
        let period = (self.config.retention / 4).clamp(Duration::from_millis(50), Duration::from_secs(30));
        loop {
            tokio::select! {
                _ = self.shutdown.cancelled() => return,
                _ = tokio::time::sleep(period) => match self.store.expire(SystemTime::now()).await {
                    Ok(gone) if gone.is_empty() => {}
                    Ok(gone) => {
                        self.live.remove_all(&gone);
                        tracing::info!(count = gone.len(), "expired finished jobs");
                    }
                    Err(e) => tracing::error!(error = %e, "cannot delete expired jobs; trying again later"),
                },
            }
        }
    }

    fn cancel_reason(&self) -> String {
        if self.shutdown.is_cancelled() {
            super::job::SHUTDOWN_REASON.to_owned()
        } else {
            super::job::CANCEL_REASON.to_owned()
        }
    }

    async fn drive(self: Arc<Self>, job: Job, permit: Slot) {
        let permit = tokio::select! {
            biased;
            _ = job.token.cancelled() => None,
            p = permit.wait() => p.ok(),
        };
        let outcome = match permit {
            None => Outcome::Cancelled,
            Some(permit) => {
                self.running.fetch_add(1, Ordering::SeqCst);
                let outcome = self.solve(&job).await;
                self.running.fetch_sub(1, Ordering::SeqCst);
                // The next job may start while this one's results are written.
                drop(permit);
                outcome
            }
        };
        self.conclude(&job, outcome).await;
        job.live.follow(None);
        self.active.fetch_sub(1, Ordering::SeqCst);
        // Dropping `job.status` closes the job's channel: event streams send the final state and end.
    }

    /// Records how a job ended: given back to the store if shutdown stopped it, else its results
    /// (if it has any) and then its final state.
    async fn conclude(&self, job: &Job, outcome: Outcome) {
        if job.lost.is_cancelled() {
            tracing::warn!("not recording how the job ended: another worker holds it now");
            return;
        }
        let (state, stop, reason) = match outcome {
            Outcome::Cancelled if self.shutdown.is_cancelled() => return self.release(job).await,
            Outcome::Cancelled => (JobState::Cancelled, None, Some(self.cancel_reason())),
            Outcome::Failed(reason) => (JobState::Failed, None, Some(reason)),
            Outcome::Solved(last) => {
                let stop = last.stop.unwrap_or(StopReason::Cancelled);
                self.publish(job, last.clone()).await;
                let state = JobState::from_stop(stop);
                if state == JobState::Cancelled && self.shutdown.is_cancelled() {
                    return self.release(job).await;
                }
                if !self.save_results(job, last).await && job.claimed {
                    // Given back to the shared queue, to be run again, rather than finished
                    // without the results every node should serve.
                    return self.release(job).await;
                }
                let reason = (state == JobState::Cancelled).then(|| self.cancel_reason());
                (state, Some(stop), reason)
            }
        };
        let logged = reason.clone().unwrap_or_default();
        let at = SystemTime::now();
        self.transition(job, Transition::Finish { state, stop, reason, at }).await;
        self.metrics.finished.get_or_create(&StateLabel { state: state.as_str().into() }).inc();
        tracing::info!(state = state.as_str(), reason = logged, "job finished");
    }

    /// Hands a job that shutdown stopped back to the store.
    async fn release(&self, job: &Job) {
        let expected = job.status.borrow().revision;
        match self.store.release(job.id, expected, SystemTime::now()).await {
            Ok(r) => {
                tracing::info!(state = r.state.as_str(), "stopped by shutdown; given back to the store");
                job.status.send_replace(r);
            }
            Err(e) => tracing::error!(error = %e, "cannot give a job stopped by shutdown back to the store"),
        }
    }

    /// Records a state change and tells the job's followers. The driver is the only writer of a
    /// live job's record, so a conflict means a change from elsewhere: it is applied on top of
    /// that once.
    ///
    /// A claimed job's change is tried again while the shared database does not answer, as long as
    /// the job's lease is this process's (for a few lease periods at most).
    async fn transition(&self, job: &Job, change: Transition) {
        let mut expected = job.status.borrow().revision;
        let (mut conflicts, began) = (0, Instant::now());
        loop {
            match self.store.record_state(job.id, expected, change.clone()).await {
                Ok(r) => {
                    job.status.send_replace(r);
                    return;
                }
                Err(UpdateError::Conflict(current)) => {
                    tracing::warn!(revision = current.revision, "the job's record changed meanwhile");
                    expected = current.revision;
                    job.status.send_replace(current);
                    conflicts += 1;
                    if conflicts == 2 {
                        tracing::error!(?change, "the job's record keeps changing; its state change is lost");
                        return;
                    }
                }
                Err(UpdateError::Gone) => return,
                Err(UpdateError::Lost) => {
                    tracing::warn!(?change, "not recorded: another worker holds the job now");
                    job.lost.cancel();
                    return;
                }
                Err(UpdateError::Storage(e)) => {
                    self.metrics.storage_errors.inc();
                    if self.may_retry(job, began) {
                        tracing::warn!(error = %e, ?change, "cannot record the job's state yet; trying again");
                        tokio::time::sleep(SHARED_RETRY).await;
                        continue;
                    }
                    tracing::error!(error = %e, ?change, "cannot record the job's state");
                    return;
                }
            }
        }
    }

    /// Whether a failed write for a claimed job is tried again: while its lease is this process's
    /// and for a few lease periods since `began` (beyond, the lease has run out in the database too
    /// and the job is, or will be, another worker's).
    fn may_retry(&self, job: &Job, began: Instant) -> bool {
        job.claimed && !job.lost.is_cancelled() && began.elapsed() < self.config.lease * 3
    }

    async fn publish(&self, job: &Job, snap: Arc<Snapshot>) {
        job.live.set_snapshot(snap.clone());
        let before = job.status.borrow().clone();
        match self.store.record_progress(job.id, before.revision, snap.progress, snap.version).await {
            Ok(r) => {
                self.metrics.shots.inc_by(snap.progress.shots.saturating_sub(before.progress.shots));
                job.status.send_replace(r);
            }
            Err(UpdateError::Gone) => {}
            Err(UpdateError::Lost) => {
                tracing::warn!("the job's lease was lost (another worker takes it over); stopping it here");
                job.lost.cancel();
                job.token.cancel();
            }
            Err(UpdateError::Conflict(current)) => {
                tracing::warn!(revision = current.revision, "the job's record changed meanwhile");
                job.status.send_replace(current);
            }
            Err(UpdateError::Storage(e)) => tracing::warn!(error = %e, "cannot record the job's progress"),
        }
        if snap.stop.is_none() {
            self.store_snapshot(job, &snap).await;
        }
    }

    /// Keeps a claimed job's snapshot in the shared queue, at most every
    /// `snapshot_store_interval`, for the nodes that do not run the job to show.
    async fn store_snapshot(&self, job: &Job, snap: &Arc<Snapshot>) {
        let Some(shared) = self.shared.as_ref().filter(|_| job.claimed) else { return };
        {
            let mut stored = job.stored.lock().unwrap_or_else(|p| p.into_inner());
            if stored.is_some_and(|t| t.elapsed() < self.config.snapshot_store_interval) {
                return;
            }
            *stored = Some(Instant::now());
        }
        let record = job.status.borrow().clone();
        let Some(model) = job.live.model() else { return };
        let image = match Variant::default_for(crate::output::Format::PNG, &record, &self.config) {
            Ok(variant) => {
                let tag = variant.etag(&record, snap.version);
                self.renderer.output(&tag, model, snap.clone(), variant).await
            }
            Err(e) => Err(e),
        };
        let stored = match image {
            Ok(image) => shared.queue.put_snapshot(job.id, &snap.values, image).await,
            Err(e) => Err(StoreError(e.to_string())),
        };
        if let Err(e) = stored {
            tracing::warn!(error = %e, "cannot store the job's snapshot");
        }
    }

    /// Renders a finished job's results (which also fill the image cache) and stores them; a
    /// store that cannot keep them keeps the job unfinished, so that a restart runs it again.
    /// Whether the store has them (or there were none to make).
    async fn save_results(&self, job: &Job, last: Arc<Snapshot>) -> bool {
        let record = job.status.borrow().clone();
        let Some(model) = job.live.model() else { return true };
        let results = match self.renderer.results(&record, model, last, &self.config).await {
            Ok(r) => r,
            Err(e) => {
                tracing::error!(error = %e, "cannot render the job's results");
                return true;
            }
        };
        let began = Instant::now();
        loop {
            match self.store.put_results(job.id, &results).await {
                Ok(()) => return true,
                Err(e) => {
                    self.metrics.storage_errors.inc();
                    if self.may_retry(job, began) {
                        tracing::warn!(error = %e, "cannot store the job's results yet; trying again");
                        tokio::time::sleep(SHARED_RETRY).await;
                        continue;
                    }
                    tracing::error!(error = %e, "cannot store the job's results; they stay in memory and a restart runs the job again");
                    return false;
                }
            }
        }
    }

    /// The job's model: the one it was submitted with, or one rebuilt from its kept submission.
    async fn model(&self, job: &Job) -> Result<Arc<Prepared>, String> {
        let settings = job.status.borrow().settings.clone();
        job.live
            .model_or(|| upload::rebuild(&*self.store, job.id, settings, &self.config, &self.imports, &self.metrics))
            .await
    }

    async fn solve(&self, job: &Job) -> Outcome {
        if job.token.is_cancelled() {
            return Outcome::Cancelled;
        }
        if !job.claimed {
            // A claimed job is running already: the claim was its start.
            self.transition(job, Transition::Start { at: SystemTime::now() }).await;
        }
        let model = match self.model(job).await {
            Ok(m) => m,
            Err(reason) => {
                tracing::error!(%reason, "cannot rebuild the job's scene");
                let when = if job.claimed { "by the worker that took it" } else { "after a restart" };
                return Outcome::Failed(format!("the job's scene could not be rebuilt {when}: {reason}"));
            }
        };
        tracing::info!("solving");
        let cancel = CancelToken::new();
        let (snap_tx, snap_rx) = watch::channel::<Option<Arc<Snapshot>>>(None);
        let (done_tx, done_rx) = oneshot::channel();
        {
            let (cancel, interval, span) = (cancel.clone(), self.config.snapshot_interval, tracing::Span::current());
            let inject_panic = self.config.faults.panic_next_solve.swap(false, Ordering::SeqCst);
            self.pool.spawn(move || {
                let _entered = span.enter();
                let result = std::panic::catch_unwind(AssertUnwindSafe(|| {
                    solve::run(&model, &cancel, interval, &snap_tx, inject_panic)
                }));
                // The driver may be gone only if the runtime is shutting down; nothing to tell then.
                let _ = done_tx.send(result.map_err(|p| panic_message(&*p)));
            });
        }
        let started = Instant::now();
        let outcome = self.relay(job, &cancel, snap_rx, done_rx).await;
        self.metrics.solve_seconds.observe(started.elapsed().as_secs_f64());
        match outcome {
            Ok(Ok(last)) => Outcome::Solved(last),
            Ok(Err(panic)) => {
                tracing::error!(%panic, "the solve panicked");
                Outcome::Failed("internal error: the solve failed (the server log has the details)".to_owned())
            }
            Err(_) => {
                tracing::error!("the solver thread ended without an answer");
                Outcome::Failed("internal error: the solver thread ended without an answer".to_owned())
            }
        }
    }

    /// Relays a running solve's snapshots and the job's cancellation until the solve answers.
    async fn relay(
        &self,
        job: &Job,
        cancel: &CancelToken,
        mut snap_rx: watch::Receiver<Option<Arc<Snapshot>>>,
        mut done_rx: oneshot::Receiver<Result<Arc<Snapshot>, String>>,
    ) -> Result<Result<Arc<Snapshot>, String>, oneshot::error::RecvError> {
        let (mut snapshots_open, mut cancel_sent) = (true, false);
        loop {
            tokio::select! {
                r = &mut done_rx => return r,
                _ = job.token.cancelled(), if !cancel_sent => {
                    cancel.cancel();
                    cancel_sent = true;
                }
                changed = snap_rx.changed(), if snapshots_open => match changed {
                    Ok(()) => {
                        let latest = snap_rx.borrow_and_update().clone();
                        if let Some(s) = latest {
                            self.publish(job, s).await;
                        }
                    }
                    Err(_) => snapshots_open = false,
                },
            }
        }
    }
}

/// One job as its driver holds it.
struct Job {
    id: JobId,
    live: Arc<LiveJob>,
    token: CancellationToken,
    status: watch::Sender<Arc<JobRecord>>,
    /// Claimed from a shared queue, under this process's lease.
    claimed: bool,
    /// Cancelled when the lease is lost: the job is another worker's, and nothing more is recorded.
    lost: CancellationToken,
    /// When a snapshot was last kept in the shared queue.
    stored: std::sync::Mutex<Option<Instant>>,
}
