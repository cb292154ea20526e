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

use super::config::Config;
use super::error::ApiError;
use super::images::Renderer;
use super::job::{Fingerprint, JobId, JobRecord, JobState, Snapshot, Source, Transition};
use super::live::{Following, LiveCache, LiveJob};
use super::metrics::{Metrics, StateLabel};
use super::solve;
use super::store::{InsertError, Persistence, UpdateError};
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
use tokio::sync::{oneshot, watch, AcquireError, OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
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
}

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
        let Parts { config, store, live, metrics, renderer, imports, shutdown } = parts;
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
        }))
    }

    /// Most jobs that may be queued or running at once.
    fn capacity(&self) -> usize {
        self.config.queue + self.config.workers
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
        self.start_driver(inserted.record.clone(), live);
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
            self.start_driver(record, live);
        }
    }

    /// Follows a stored job with a driver task; a job without a model gets one rebuilt when it
    /// starts. Jobs get their worker in the order of these calls.
    fn start_driver(self: &Arc<Self>, record: Arc<JobRecord>, live: Arc<LiveJob>) {
        let id = record.id;
        let (status_tx, status_rx) = watch::channel(record);
        let token = self.shutdown.child_token();
        live.follow(Some(Following { cancel: token.clone(), status: status_rx }));
        // Take a place in the semaphore's FIFO now, not when the task first runs (tasks spawned
        // together start in any order): the first poll of `acquire_owned` enqueues the waiter, and
        // the task's own polls then wait for it (a boxed future may move after being polled).
        let mut acquire: Acquire = Box::pin(self.slots.clone().acquire_owned());
        let permit = match acquire.as_mut().poll(&mut Context::from_waker(Waker::noop())) {
            Poll::Ready(p) => Slot::Ready(p),
            Poll::Pending => Slot::Waiting(acquire),
        };
        let span = tracing::info_span!("job", id = %id);
        let this = self.clone();
        let job = Job { id, live, token, status: status_tx };
        self.tracker.spawn(async move { this.drive(job, permit).await }.instrument(span));
    }

    /// Asks a queued or running job to stop. Returns the job as stored and whether it was still
    /// live (a finished job is left as it is: cancelling is idempotent).
    pub async fn cancel(&self, id: JobId) -> Result<Option<(Arc<JobRecord>, bool)>, ApiError> {
        let following = self.live.get(id).and_then(|l| l.following());
        if let Some(f) = &following {
            f.cancel.cancel();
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

    /// A receiver of the job's record as it changes; `None` once the job has finished (its stored
    /// record is then final).
    pub fn subscribe(&self, id: JobId) -> Option<watch::Receiver<Arc<JobRecord>>> {
        self.live.get(id).and_then(|l| l.following()).map(|f| f.status)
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
            "cancelled by request".to_owned()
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
                self.save_results(job, last).await;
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
    async fn transition(&self, job: &Job, change: Transition) {
        let mut expected = job.status.borrow().revision;
        for _ in 0..2 {
            match self.store.record_state(job.id, expected, change.clone()).await {
                Ok(r) => {
                    job.status.send_replace(r);
                    return;
                }
                Err(UpdateError::Conflict(current)) => {
                    tracing::warn!(revision = current.revision, "the job's record changed meanwhile");
                    expected = current.revision;
                    job.status.send_replace(current);
                }
                Err(UpdateError::Gone) => return,
                Err(UpdateError::Storage(e)) => {
                    self.metrics.storage_errors.inc();
                    tracing::error!(error = %e, ?change, "cannot record the job's state");
                    return;
                }
            }
        }
        tracing::error!(?change, "the job's record keeps changing; its state change is lost");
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
            Err(UpdateError::Conflict(current)) => {
                tracing::warn!(revision = current.revision, "the job's record changed meanwhile");
                job.status.send_replace(current);
            }
            Err(UpdateError::Storage(e)) => tracing::warn!(error = %e, "cannot record the job's progress"),
        }
    }

    /// Renders a finished job's results (which also fill the image cache) and stores them; a
    /// store that cannot keep them keeps the job unfinished, so that a restart runs it again.
    async fn save_results(&self, job: &Job, last: Arc<Snapshot>) {
        let record = job.status.borrow().clone();
        let Some(model) = job.live.model() else { return };
        let results = match self.renderer.results(&record, model, last, &self.config).await {
            Ok(r) => r,
            Err(e) => {
                tracing::error!(error = %e, "cannot render the job's results");
                return;
            }
        };
        if let Err(e) = self.store.put_results(job.id, &results).await {
            self.metrics.storage_errors.inc();
            tracing::error!(error = %e, "cannot store the job's results; they stay in memory and a restart runs the job again");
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
        self.transition(job, Transition::Start { at: SystemTime::now() }).await;
        let model = match self.model(job).await {
            Ok(m) => m,
            Err(reason) => {
                tracing::error!(%reason, "cannot rebuild the job's scene");
                return Outcome::Failed(format!("the job could not be restored after a restart: {reason}"));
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
}
