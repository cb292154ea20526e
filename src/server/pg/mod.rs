//! The job store and queue on PostgreSQL (`--database`), shared by API nodes and workers.
//!
//! # Tables (`migrations/`, applied at startup)
//!
//! - `hemirad_jobs`: one row per job — the record (state, revision, attempt, progress columns,
//!   times, settings and scene summary as JSON, the idempotency key, unique), and the queue: the
//!   submission order (`seq`), the lease (`locked_by`, `locked_until` on the database's clock),
//!   how many leases ran out (`lost_leases`), and a client's cancel request.
//! - `hemirad_submissions`: the upload each job was made from, which every worker rebuilds the
//!   job's model from (import and meshing are deterministic).
//! - `hemirad_snapshots`: a running job's latest stored snapshot (values and default image),
//!   written at most every `--snapshot-store-interval`, so any node shows any job.
//! - `hemirad_final_snapshots`, `hemirad_results`: a finished job's last snapshot and its default
//!   view in every output format, served byte for byte.
//!
//! Blobs are `bytea`, not large objects: each is one value of a row that is deleted with its job
//! (`ON DELETE CASCADE`, in the same transaction), read and written whole as the service serves
//! them, and far below `bytea`'s 1 GiB (a 200 000-element snapshot is about 10 MB); large objects
//! would need their own unlinking (orphans otherwise) and a separate API, for streaming the
//! service does not need. PostgreSQL stores large values out of line (TOAST), so rows stay small
//! for the queue's scans.
//!
//! With `--blob-store URL`, snapshots and results are objects of an object store instead, their
//! rows naming them ([`blobs`]); submissions stay in the database either way.
//!
//! # Concurrency
//!
//! Workers claim with `SELECT … FOR UPDATE SKIP LOCKED` in submission order, so two workers never
//! wait on or take the same job. Every write a worker makes for a job it runs — progress,
//! snapshots, results, its final state — names the lease holder and the revision it read, in the
//! same statement or transaction, so only the worker that holds a job's lease changes it. Inserts
//! take a transaction-scoped advisory lock (the capacity and key checks and the insert are one
//! step); expiry and lease maintenance take a *try* lock, so one node does them at a time and the
//! others skip their turn. Triggers send `NOTIFY` on every change (see `0001_jobs.sql`); one
//! `LISTEN` connection per process turns them into [`QueueEvent`]s.

mod blobs;
mod rows;

use super::disk::files::{read_snapshot, read_source, write_snapshot, write_source};
use super::job::{Fingerprint, JobId, JobRecord, JobState, Results, SnapshotValues, Source, Transition, CANCEL_REASON};
use super::queue::{CancelRequest, JobQueue, Lease, Maintenance, QueueEvent};
use super::store::{InsertError, Inserted, Persistence, StoreError, UpdateError};
use crate::output::Format;
use crate::solver::Progress;
use async_trait::async_trait;
use axum::body::Bytes;
use blobs::Blobs;
use rows::{big, bind_change, bind_insert, record, unix_ns, unsigned, uuid, CHANGE, COLUMNS};
use sqlx::migrate::Migrator;
use sqlx::postgres::{PgConnectOptions, PgListener, PgPool, PgPoolOptions, PgRow};
use sqlx::{Postgres, Row, Transaction};
use std::str::FromStr;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

/// The schema's migrations, embedded at build time; every node applies the missing ones at
/// startup (sqlx takes an advisory lock for it, so nodes starting together do not race).
pub static MIGRATOR: Migrator = sqlx::migrate!("./migrations");

/// Advisory lock keys (transaction-scoped): inserts, and the maintenance one node does at a time.
const INSERT_LOCK: i64 = 0x6865_6d69_7261_6401;
const MAINTAIN_LOCK: i64 = 0x6865_6d69_7261_6402;
const EXPIRE_LOCK: i64 = 0x6865_6d69_7261_6403;
/// The channels the triggers notify.
const CHANNELS: [&str; 3] = ["hemirad_work", "hemirad_job", "hemirad_cancel"];
/// Events held for slow listeners in this process before they are told they lagged (and resync).
const EVENT_BACKLOG: usize = 1024;
/// Pause before connecting again after the listening connection failed.
const RECONNECT: Duration = Duration::from_millis(500);

/// Why a job whose lease ran out too often failed.
pub fn lost_reason(times: u32) -> String {
    format!(
        "the workers running this job stopped renewing its lease {times} times (a crash or a lost connection each \
         time); it is not tried again"
    )
}

/// How to open the store.
#[derive(Clone, Debug)]
pub struct PgOptions {
    /// Jobs stored in all (`--max-jobs`): beyond, the first-finished job is evicted.
    pub max_jobs: usize,
    /// Jobs that may wait for a worker, across every node (`--queue`).
    pub queue: usize,
    /// This process's name as a lease holder; unique among the processes sharing the database.
    pub node: String,
    /// Connections this process keeps.
    pub connections: u32,
    /// How long startup waits for the database to answer.
    pub connect_wait: Duration,
    /// An object store URL for snapshots and results (`--blob-store`); `None`: `bytea` columns.
    pub blob_store: Option<String>,
}

/// Jobs in PostgreSQL.
pub struct PgStore {
    pool: PgPool,
    opts: PgOptions,
    events: broadcast::Sender<QueueEvent>,
    blobs: Blobs,
    /// Stops the listening task when the store goes.
    stop: CancellationToken,
}

fn db(e: impl std::fmt::Display) -> StoreError {
    StoreError(format!("the database: {e}"))
}

/// A process name that no other process shares: host, process id and a random part.
pub fn node_name() -> String {
    let host = std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_owned()).unwrap_or_default();
    let host = if host.is_empty() { "host".to_owned() } else { host };
    let tag = uuid::Uuid::now_v7().simple().to_string();
    format!("{host}-{}-{}", std::process::id(), &tag[tag.len() - 8..])
}

impl PgStore {
    /// Connects to the database at `url` (a libpq URL: `postgres://user@host/db`, or with a unix
    /// socket folder, `postgresql:///db?host=/run/postgresql&user=postgres`), waiting up to
    /// `connect_wait` for it to answer, applies the missing migrations and starts listening.
    pub async fn connect(url: &str, opts: PgOptions) -> Result<PgStore, StoreError> {
        // A bad blob store URL is refused before anything waits on the database.
        Blobs::open(opts.blob_store.as_deref())?;
        let connect = PgConnectOptions::from_str(url)
            .map_err(|e| StoreError(format!("the database URL is not valid: {e}")))?
            .application_name("hemirad");
        let pool = PgPoolOptions::new()
            .max_connections(opts.connections.max(2))
            .acquire_timeout(Duration::from_secs(5))
            .connect_lazy_with(connect);
        let t = Instant::now();
        loop {
            match MIGRATOR.run(&pool).await {
                Ok(()) => break,
                Err(e) if t.elapsed() < opts.connect_wait => {
                    tracing::warn!(error = %e, "the database is not ready; trying again");
                    tokio::time::sleep(Duration::from_millis(500)).await;
                }
                Err(e) => return Err(StoreError(format!("cannot prepare the database: {e}"))),
            }
        }
        PgStore::over(pool, opts)
    }

    /// The store over a pool whose database is migrated already (tests: see [`MIGRATOR`]).
    pub fn over(pool: PgPool, opts: PgOptions) -> Result<PgStore, StoreError> {
        let blobs = Blobs::open(opts.blob_store.as_deref())?;
        let (events, _) = broadcast::channel(EVENT_BACKLOG);
        let stop = CancellationToken::new();
        tokio::spawn(listen(pool.clone(), events.clone(), stop.clone()));
        Ok(PgStore { pool, opts, events, blobs, stop })
    }

    pub fn pool(&self) -> &PgPool {
        &self.pool
    }

    async fn begin(&self) -> Result<Transaction<'static, Postgres>, StoreError> {
        self.pool.begin().await.map_err(db)
    }

    /// The job's row, locked for this transaction.
    async fn locked(
        tx: &mut Transaction<'static, Postgres>,
        id: JobId,
        extra: &str,
    ) -> Result<Option<PgRow>, StoreError> {
        sqlx::query(&format!("SELECT {COLUMNS}{extra} FROM hemirad_jobs WHERE id = $1 FOR UPDATE"))
            .bind(uuid(id))
            .fetch_optional(&mut **tx)
            .await
            .map_err(db)
    }

    /// Writes a changed record (its revision already bumped); `lease`: what becomes of the lease.
    async fn write(tx: &mut Transaction<'static, Postgres>, r: &JobRecord, lease: &str) -> Result<(), StoreError> {
        bind_change(sqlx::query(&format!("UPDATE hemirad_jobs SET {CHANGE}{lease} WHERE id = $1")), r)
            .execute(&mut **tx)
            .await
            .map_err(db)?;
        Ok(())
    }

    /// A change a lease holder makes: checked against the revision it read and its lease, applied
    /// to the record, written with `lease` (SQL assignments for the lease columns, or nothing).
    async fn holder_change(
        &self,
        id: JobId,
        expected: u64,
        change: impl FnOnce(&mut JobRecord),
        lease: &str,
    ) -> Result<Arc<JobRecord>, UpdateError> {
        let mut tx = self.begin().await?;
        let row = PgStore::locked(&mut tx, id, ", locked_by").await?.ok_or(UpdateError::Gone)?;
        let mut r = record(&row)?;
        if r.revision != expected {
            return Err(UpdateError::Conflict(Arc::new(r)));
        }
        let holder: Option<String> = row.try_get("locked_by").map_err(db)?;
        if holder.as_deref() != Some(self.opts.node.as_str()) {
            return Err(UpdateError::Lost);
        }
        change(&mut r);
        r.revision = expected + 1;
        PgStore::write(&mut tx, &r, lease).await?;
        tx.commit().await.map_err(db)?;
        Ok(Arc::new(r))
    }
}

impl PgStore {
    /// One value (`column`: `snapshot` or `image`) of a running job's stored snapshot of its
    /// current attempt, with the snapshot's version.
    async fn running_blob(&self, id: JobId, column: &str) -> Result<Option<(u64, Bytes)>, StoreError> {
        let sql = format!(
            "SELECT s.version, s.{column} AS bytes, s.{column}_object AS object FROM hemirad_snapshots s \
             JOIN hemirad_jobs j ON j.id = s.job_id AND j.attempt = s.attempt WHERE s.job_id = $1"
        );
        let mut tries = 0;
        loop {
            let row = sqlx::query(&sql).bind(uuid(id)).fetch_optional(&self.pool).await.map_err(db)?;
            let Some(row) = row else { return Ok(None) };
            let v: i64 = row.try_get("version").map_err(db)?;
            let (bytes, object) = (row.try_get("bytes").map_err(db)?, row.try_get("object").map_err(db)?);
            match self.blobs.get(bytes, object).await {
                Ok(b) => return Ok(Some((unsigned(v), b))),
                // The worker replaced the snapshot between the read and the fetch: read again.
                Err(_) if tries == 0 => tries += 1,
                Err(e) => return Err(e),
            }
        }
    }
}

impl Drop for PgStore {
    fn drop(&mut self) {
        self.stop.cancel();
    }
}

/// Turns notifications into events until `stop`; after every (re)connection, a
/// [`QueueEvent::Resync`], since notifications sent meanwhile are lost.
async fn listen(pool: PgPool, events: broadcast::Sender<QueueEvent>, stop: CancellationToken) {
    let mut failing = false;
    while !stop.is_cancelled() {
        let connected = async {
            let mut l = PgListener::connect_with(&pool).await?;
            l.listen_all(CHANNELS).await?;
            Ok::<_, sqlx::Error>(l)
        };
        let mut listener = match tokio::select! { _ = stop.cancelled() => return, l = connected => l } {
            Ok(l) => l,
            Err(e) => {
                if !failing {
                    tracing::warn!(error = %e, "cannot listen to the database; trying again");
                    failing = true;
                }
                tokio::time::sleep(RECONNECT).await;
                continue;
            }
        };
        if failing {
            tracing::info!("listening to the database again");
            failing = false;
        }
        let _ = events.send(QueueEvent::Resync);
        loop {
            let next = tokio::select! { _ = stop.cancelled() => return, n = listener.try_recv() => n };
            let n = match next {
                Ok(Some(n)) => n,
                // The connection dropped: notifications may be lost; listen anew.
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = %e, "the database's notifications stopped; listening again");
                    tokio::time::sleep(RECONNECT).await;
                    break;
                }
            };
            let id = || uuid::Uuid::try_parse(n.payload()).ok().map(JobId::from_uuid);
            let event = match n.channel() {
                "hemirad_work" => Some(QueueEvent::Work),
                "hemirad_job" => id().map(QueueEvent::Changed),
                "hemirad_cancel" => id().map(QueueEvent::Cancel),
                _ => None,
            };
            if let Some(e) = event {
                // Nobody listening in this process is fine.
                let _ = events.send(e);
            }
        }
    }
}

/// The values a lease's columns take when the lease ends.
const LEASE_ENDS: &str = ", locked_by = NULL, locked_until = NULL, cancel_requested = false";

#[async_trait]
impl Persistence for PgStore {
    async fn insert(&self, job: JobRecord, submission: Source) -> Result<Inserted, InsertError> {
        let mut blob = Vec::with_capacity(submission.len() + 256);
        write_source(&mut blob, &submission).map_err(db)?;
        let mut tx = self.begin().await?;
        sqlx::query("SELECT pg_advisory_xact_lock($1)").bind(INSERT_LOCK).execute(&mut *tx).await.map_err(db)?;
        if let Some((key, _)) = &job.idempotency {
            let found = sqlx::query("SELECT id, idempotency_fp FROM hemirad_jobs WHERE idempotency_key = $1")
                .bind(key)
                .fetch_optional(&mut *tx)
                .await
                .map_err(db)?;
            if let Some(row) = found {
                let existing = JobId::from_uuid(row.try_get("id").map_err(db)?);
                let fp: Vec<u8> = row.try_get("idempotency_fp").map_err(db)?;
                let fingerprint: Fingerprint = fp.try_into().map_err(|_| db("a fingerprint is not 32 bytes"))?;
                return Err(InsertError::KeyTaken { existing, fingerprint });
            }
        }
        let counts = sqlx::query(
            "SELECT count(*) FILTER (WHERE state = 'queued') AS queued, count(*) AS total FROM hemirad_jobs",
        )
        .fetch_one(&mut *tx)
        .await
        .map_err(db)?;
        let queued: i64 = counts.try_get("queued").map_err(db)?;
        let total: i64 = counts.try_get("total").map_err(db)?;
        if queued >= big(self.opts.queue as u64) {
            return Err(InsertError::QueueFull { capacity: self.opts.queue });
        }
        let mut evicted = Vec::new();
        if total >= big(self.opts.max_jobs as u64) {
            let gone = sqlx::query(
                "DELETE FROM hemirad_jobs WHERE id = (SELECT id FROM hemirad_jobs WHERE state NOT IN ('queued', 'running') \
                 ORDER BY finished_ns LIMIT 1) RETURNING id",
            )
            .fetch_optional(&mut *tx)
            .await
            .map_err(db)?;
            match gone {
                Some(row) => evicted.push(JobId::from_uuid(row.try_get("id").map_err(db)?)),
                None => return Err(InsertError::Full { capacity: self.opts.max_jobs }),
            }
        }
        bind_insert(&job)?.execute(&mut *tx).await.map_err(db)?;
        sqlx::query("INSERT INTO hemirad_submissions (job_id, source) VALUES ($1, $2)")
            .bind(uuid(job.id))
            .bind(blob)
            .execute(&mut *tx)
            .await
            .map_err(db)?;
        tx.commit().await.map_err(db)?;
        for id in &evicted {
            self.blobs.delete_job(*id).await;
        }
        Ok(Inserted { record: Arc::new(job), evicted })
    }

    async fn get(&self, id: JobId) -> Result<Option<Arc<JobRecord>>, StoreError> {
        let row = sqlx::query(&format!("SELECT {COLUMNS} FROM hemirad_jobs WHERE id = $1"))
            .bind(uuid(id))
            .fetch_optional(&self.pool)
            .await
            .map_err(db)?;
        row.map(|r| record(&r).map(Arc::new)).transpose()
    }

    async fn find_key(&self, key: &str) -> Result<Option<(JobId, Fingerprint)>, StoreError> {
        let row = sqlx::query("SELECT id, idempotency_fp FROM hemirad_jobs WHERE idempotency_key = $1")
            .bind(key)
            .fetch_optional(&self.pool)
            .await
            .map_err(db)?;
        let Some(row) = row else { return Ok(None) };
        let fp: Vec<u8> = row.try_get("idempotency_fp").map_err(db)?;
        let fp: Fingerprint = fp.try_into().map_err(|_| db("a fingerprint is not 32 bytes"))?;
        Ok(Some((JobId::from_uuid(row.try_get("id").map_err(db)?), fp)))
    }

    async fn list(&self, state: Option<JobState>, limit: usize) -> Result<Vec<Arc<JobRecord>>, StoreError> {
        let sql = format!(
            "SELECT {COLUMNS} FROM hemirad_jobs WHERE ($1::text IS NULL OR state = $1) ORDER BY seq DESC LIMIT $2"
        );
        let rows = sqlx::query(&sql)
            .bind(state.map(JobState::as_str))
            .bind(big(limit as u64))
            .fetch_all(&self.pool)
            .await
            .map_err(db)?;
        rows.iter().map(|row| record(row).map(Arc::new)).collect()
    }

    async fn count(&self) -> Result<[usize; JobState::ALL.len()], StoreError> {
        let rows = sqlx::query("SELECT state, count(*) AS n FROM hemirad_jobs GROUP BY state")
            .fetch_all(&self.pool)
            .await
            .map_err(db)?;
        let mut counts = [0; JobState::ALL.len()];
        for row in rows {
            let state: String = row.try_get("state").map_err(db)?;
            let n: i64 = row.try_get("n").map_err(db)?;
            if let Some(i) = JobState::ALL.iter().position(|s| s.as_str() == state) {
                counts[i] = usize::try_from(n).unwrap_or(0);
            }
        }
        Ok(counts)
    }

    async fn queued(&self) -> Result<Vec<Arc<JobRecord>>, StoreError> {
        let sql = format!("SELECT {COLUMNS} FROM hemirad_jobs WHERE state = 'queued' ORDER BY seq");
        let rows = sqlx::query(&sql).fetch_all(&self.pool).await.map_err(db)?;
        rows.iter().map(|row| record(row).map(Arc::new)).collect()
    }

    async fn record_state(&self, id: JobId, expected: u64, change: Transition) -> Result<Arc<JobRecord>, UpdateError> {
        let ends = match &change {
            Transition::Finish { .. } => LEASE_ENDS,
            Transition::Release => LEASE_ENDS,
            Transition::Start { .. } => "",
        };
        self.holder_change(id, expected, |r| r.apply(&change), ends).await
    }

    async fn record_progress(
        &self,
        id: JobId,
        expected: u64,
        progress: Progress,
        snapshot: u64,
    ) -> Result<Arc<JobRecord>, UpdateError> {
        let row = sqlx::query(&format!(
            "UPDATE hemirad_jobs SET revision = revision + 1, shots = $4, unshot_fraction = $5, elapsed_ns = $6, \
             elements = $7, snapshot = $8 WHERE id = $1 AND revision = $2 AND locked_by = $3 RETURNING {COLUMNS}"
        ))
        .bind(uuid(id))
        .bind(big(expected))
        .bind(&self.opts.node)
        .bind(big(progress.shots))
        .bind(progress.unshot_fraction)
        .bind(big(super::disk::files::nanos(progress.elapsed)))
        .bind(big(progress.elements as u64))
        .bind(big(snapshot))
        .fetch_optional(&self.pool)
        .await
        .map_err(db)?;
        if let Some(row) = row {
            return Ok(Arc::new(record(&row)?));
        }
        // Why not: the job is gone, changed, or another worker's.
        let current = self.get(id).await?.ok_or(UpdateError::Gone)?;
        if current.revision != expected {
            return Err(UpdateError::Conflict(current));
        }
        Err(UpdateError::Lost)
    }

    async fn release(&self, id: JobId, expected: u64, _at: SystemTime) -> Result<Arc<JobRecord>, UpdateError> {
        self.record_state(id, expected, Transition::Release).await
    }

    async fn put_results(&self, id: JobId, results: &Results) -> Result<(), StoreError> {
        let mut snap = Vec::new();
        write_snapshot(&mut snap, &results.snapshot.values).map_err(db)?;
        // Objects first: a row never names one that is not there (one left by a worker that
        // turns out not to hold the job goes with the job's other objects).
        let snap = self.blobs.put(id, "final.bin", snap).await?;
        let mut files = Vec::with_capacity(results.files.len());
        for (format, bytes) in &results.files {
            files.push((format, self.blobs.put(id, format.file_name(), bytes.to_vec()).await?));
        }
        let mut tx = self.begin().await?;
        let Some(row) = PgStore::locked(&mut tx, id, ", locked_by").await? else { return Ok(()) };
        let holder: Option<String> = row.try_get("locked_by").map_err(db)?;
        if holder.as_deref() != Some(self.opts.node.as_str()) {
            tracing::info!(job = %id, "not storing results: another worker holds the job now");
            return Ok(());
        }
        sqlx::query(
            "INSERT INTO hemirad_final_snapshots (job_id, version, snapshot, object) VALUES ($1, $2, $3, $4) \
             ON CONFLICT (job_id) DO UPDATE SET version = EXCLUDED.version, snapshot = EXCLUDED.snapshot, \
             object = EXCLUDED.object",
        )
        .bind(uuid(id))
        .bind(big(results.snapshot.version))
        .bind(snap.inline)
        .bind(snap.object)
        .execute(&mut *tx)
        .await
        .map_err(db)?;
        for (format, stored) in files {
            sqlx::query(
                "INSERT INTO hemirad_results (job_id, format, bytes, object) VALUES ($1, $2, $3, $4) \
                 ON CONFLICT (job_id, format) DO UPDATE SET bytes = EXCLUDED.bytes, object = EXCLUDED.object",
            )
            .bind(uuid(id))
            .bind(format.file_name())
            .bind(stored.inline)
            .bind(stored.object)
            .execute(&mut *tx)
            .await
            .map_err(db)?;
        }
        // The running snapshot has served its purpose: the results show the last one.
        sqlx::query("DELETE FROM hemirad_snapshots WHERE job_id = $1")
            .bind(uuid(id))
            .execute(&mut *tx)
            .await
            .map_err(db)?;
        tx.commit().await.map_err(db)
    }

    async fn result(&self, id: JobId, format: Format) -> Result<Option<Bytes>, StoreError> {
        let row = sqlx::query("SELECT bytes, object FROM hemirad_results WHERE job_id = $1 AND format = $2")
            .bind(uuid(id))
            .bind(format.file_name())
            .fetch_optional(&self.pool)
            .await
            .map_err(db)?;
        let Some(row) = row else { return Ok(None) };
        let (bytes, object) = (row.try_get("bytes").map_err(db)?, row.try_get("object").map_err(db)?);
        self.blobs.get(bytes, object).await.map(Some)
    }

    async fn final_snapshot(&self, id: JobId) -> Result<Option<SnapshotValues>, StoreError> {
        let row = sqlx::query("SELECT snapshot, object FROM hemirad_final_snapshots WHERE job_id = $1")
            .bind(uuid(id))
            .fetch_optional(&self.pool)
            .await
            .map_err(db)?;
        let Some(row) = row else { return Ok(None) };
        let (bytes, object) = (row.try_get("snapshot").map_err(db)?, row.try_get("object").map_err(db)?);
        let bytes = self.blobs.get(bytes, object).await?;
        read_snapshot(&bytes).map(Some).map_err(|e| StoreError(format!("job {id}: the stored final snapshot: {e}")))
    }

    async fn submission(&self, id: JobId) -> Result<Option<Source>, StoreError> {
        let row = sqlx::query("SELECT source FROM hemirad_submissions WHERE job_id = $1")
            .bind(uuid(id))
            .fetch_optional(&self.pool)
            .await
            .map_err(db)?;
        let Some(row) = row else { return Ok(None) };
        let bytes = Bytes::from(row.try_get::<Vec<u8>, _>("source").map_err(db)?);
        read_source(&bytes).map(Some).map_err(|e| StoreError(format!("job {id}: the stored submission: {e}")))
    }

    async fn remove(&self, id: JobId) -> Result<Option<Arc<JobRecord>>, StoreError> {
        let row = sqlx::query(&format!("DELETE FROM hemirad_jobs WHERE id = $1 RETURNING {COLUMNS}"))
            .bind(uuid(id))
            .fetch_optional(&self.pool)
            .await
            .map_err(db)?;
        if row.is_some() {
            self.blobs.delete_job(id).await;
        }
        row.map(|r| record(&r).map(Arc::new)).transpose()
    }

    async fn expire(&self, now: SystemTime) -> Result<Vec<JobId>, StoreError> {
        let mut tx = self.begin().await?;
        let mine: bool = sqlx::query_scalar("SELECT pg_try_advisory_xact_lock($1)")
            .bind(EXPIRE_LOCK)
            .fetch_one(&mut *tx)
            .await
            .map_err(db)?;
        if !mine {
            return Ok(Vec::new());
        }
        let rows = sqlx::query(
            "DELETE FROM hemirad_jobs WHERE expires_ns <= $1 AND state NOT IN ('queued', 'running') RETURNING id",
        )
        .bind(unix_ns(now))
        .fetch_all(&mut *tx)
        .await
        .map_err(db)?;
        tx.commit().await.map_err(db)?;
        let ids: Vec<JobId> =
            rows.iter().map(|r| r.try_get("id").map(JobId::from_uuid).map_err(db)).collect::<Result<_, _>>()?;
        for id in &ids {
            self.blobs.delete_job(*id).await;
        }
        Ok(ids)
    }

    async fn health(&self) -> Result<(), StoreError> {
        sqlx::query("SELECT 1").execute(&self.pool).await.map_err(db)?;
        Ok(())
    }
}

#[async_trait]
impl JobQueue for PgStore {
    fn node(&self) -> &str {
        &self.opts.node
    }

    async fn claim(&self, lease: Duration) -> Result<Option<Arc<JobRecord>>, StoreError> {
        let mut tx = self.begin().await?;
        let row = sqlx::query(&format!(
            "SELECT {COLUMNS}, claims FROM hemirad_jobs WHERE state = 'queued' ORDER BY seq LIMIT 1 \
             FOR UPDATE SKIP LOCKED"
        ))
        .fetch_optional(&mut *tx)
        .await
        .map_err(db)?;
        let Some(row) = row else { return Ok(None) };
        let mut r = record(&row)?;
        let claims: i32 = row.try_get("claims").map_err(db)?;
        if claims > 0 {
            // Run before: a new attempt, with revisions and snapshot numbers of its own.
            r.restart();
        }
        r.apply(&Transition::Start { at: SystemTime::now() });
        r.revision += 1;
        let lease_sql = ", claims = claims + 1, locked_by = $15, locked_until = now() + make_interval(secs => $16), \
                         cancel_requested = false";
        bind_change(sqlx::query(&format!("UPDATE hemirad_jobs SET {CHANGE}{lease_sql} WHERE id = $1")), &r)
            .bind(&self.opts.node)
            .bind(lease.as_secs_f64())
            .execute(&mut *tx)
            .await
            .map_err(db)?;
        sqlx::query("DELETE FROM hemirad_snapshots WHERE job_id = $1")
            .bind(uuid(r.id))
            .execute(&mut *tx)
            .await
            .map_err(db)?;
        tx.commit().await.map_err(db)?;
        Ok(Some(Arc::new(r)))
    }

    async fn renew(&self, id: JobId, lease: Duration) -> Result<Lease, StoreError> {
        let cancel: Option<bool> = sqlx::query_scalar(
            "UPDATE hemirad_jobs SET locked_until = now() + make_interval(secs => $3) \
             WHERE id = $1 AND locked_by = $2 AND state = 'running' RETURNING cancel_requested",
        )
        .bind(uuid(id))
        .bind(&self.opts.node)
        .bind(lease.as_secs_f64())
        .fetch_optional(&self.pool)
        .await
        .map_err(db)?;
        Ok(cancel.map_or(Lease::Lost, |cancel| Lease::Held { cancel }))
    }

    async fn request_cancel(&self, id: JobId) -> Result<Option<CancelRequest>, StoreError> {
        let mut tx = self.begin().await?;
        let Some(row) = PgStore::locked(&mut tx, id, "").await? else { return Ok(None) };
        let mut r = record(&row)?;
        let was_live = !r.state.is_terminal();
        match r.state {
            JobState::Queued => {
                let at = SystemTime::now();
                let reason = Some(CANCEL_REASON.to_owned());
                r.apply(&Transition::Finish { state: JobState::Cancelled, stop: None, reason, at });
                r.revision += 1;
                PgStore::write(&mut tx, &r, LEASE_ENDS).await?;
            }
            JobState::Running => {
                sqlx::query("UPDATE hemirad_jobs SET cancel_requested = true WHERE id = $1")
                    .bind(uuid(id))
                    .execute(&mut *tx)
                    .await
                    .map_err(db)?;
            }
            _ => {}
        }
        tx.commit().await.map_err(db)?;
        Ok(Some(CancelRequest { record: Arc::new(r), was_live }))
    }

    async fn put_snapshot(&self, id: JobId, values: &SnapshotValues, image: Bytes) -> Result<(), StoreError> {
        let mut snap = Vec::new();
        write_snapshot(&mut snap, values).map_err(db)?;
        let snap = self.blobs.put(id, "snapshot.bin", snap).await?;
        let image = self.blobs.put(id, "snapshot.png", image.to_vec()).await?;
        let (snap_object, image_object) = (snap.object.clone(), image.object.clone());
        // The statement's sub-queries all see the table as it was: `old` is the row it replaces.
        let replaced = sqlx::query(
            "WITH old AS (SELECT snapshot_object, image_object FROM hemirad_snapshots WHERE job_id = $1), \
             put AS (INSERT INTO hemirad_snapshots (job_id, attempt, version, snapshot, image, snapshot_object, \
             image_object) SELECT id, attempt, $3, $4, $5, $6, $7 FROM hemirad_jobs \
             WHERE id = $1 AND locked_by = $2 AND state = 'running' \
             ON CONFLICT (job_id) DO UPDATE SET attempt = EXCLUDED.attempt, version = EXCLUDED.version, \
             snapshot = EXCLUDED.snapshot, image = EXCLUDED.image, snapshot_object = EXCLUDED.snapshot_object, \
             image_object = EXCLUDED.image_object RETURNING job_id) \
             SELECT (SELECT count(*) FROM put) AS put, (SELECT snapshot_object FROM old) AS snapshot_object, \
             (SELECT image_object FROM old) AS image_object",
        )
        .bind(uuid(id))
        .bind(&self.opts.node)
        .bind(big(values.version))
        .bind(snap.inline)
        .bind(image.inline)
        .bind(snap_object.clone())
        .bind(image_object.clone())
        .fetch_one(&self.pool)
        .await;
        let replaced = match replaced {
            Ok(row) => row,
            Err(e) => {
                self.blobs.forget(snap_object).await;
                self.blobs.forget(image_object).await;
                return Err(db(e));
            }
        };
        let put: i64 = replaced.try_get("put").map_err(db)?;
        if put == 0 {
            // Not this node's job any more: nothing names the new objects.
            self.blobs.forget(snap_object).await;
            self.blobs.forget(image_object).await;
            return Ok(());
        }
        // A reader that read the old row just before reads the row again (`running_blob`).
        self.blobs.forget(replaced.try_get("snapshot_object").map_err(db)?).await;
        self.blobs.forget(replaced.try_get("image_object").map_err(db)?).await;
        Ok(())
    }

    async fn snapshot_version(&self, id: JobId) -> Result<Option<u64>, StoreError> {
        let v: Option<i64> = sqlx::query_scalar(
            "SELECT s.version FROM hemirad_snapshots s JOIN hemirad_jobs j ON j.id = s.job_id AND j.attempt = s.attempt \
             WHERE s.job_id = $1",
        )
        .bind(uuid(id))
        .fetch_optional(&self.pool)
        .await
        .map_err(db)?;
        Ok(v.map(unsigned))
    }

    async fn snapshot_image(&self, id: JobId) -> Result<Option<(u64, Bytes)>, StoreError> {
        self.running_blob(id, "image").await
    }

    async fn snapshot_values(&self, id: JobId) -> Result<Option<SnapshotValues>, StoreError> {
        let Some((_, bytes)) = self.running_blob(id, "snapshot").await? else { return Ok(None) };
        read_snapshot(&bytes).map(Some).map_err(|e| StoreError(format!("job {id}: the stored snapshot: {e}")))
    }

    async fn maintain(&self, max_lost: u32) -> Result<Maintenance, StoreError> {
        let mut tx = self.begin().await?;
        let mine: bool = sqlx::query_scalar("SELECT pg_try_advisory_xact_lock($1)")
            .bind(MAINTAIN_LOCK)
            .fetch_one(&mut *tx)
            .await
            .map_err(db)?;
        let mut done = Maintenance::default();
        if !mine {
            return Ok(done);
        }
        let rows = sqlx::query(&format!(
            "SELECT {COLUMNS}, lost_leases, cancel_requested FROM hemirad_jobs \
             WHERE state = 'running' AND locked_until < now() ORDER BY seq FOR UPDATE SKIP LOCKED"
        ))
        .fetch_all(&mut *tx)
        .await
        .map_err(db)?;
        for row in rows {
            let mut r = record(&row)?;
            let lost = u32::try_from(row.try_get::<i32, _>("lost_leases").map_err(db)?).unwrap_or(0) + 1;
            let cancel: bool = row.try_get("cancel_requested").map_err(db)?;
            let at = SystemTime::now();
            let change = if cancel {
                done.cancelled.push(r.id);
                Transition::Finish { state: JobState::Cancelled, stop: None, reason: Some(CANCEL_REASON.into()), at }
            } else if lost >= max_lost {
                done.failed.push(r.id);
                Transition::Finish { state: JobState::Failed, stop: None, reason: Some(lost_reason(lost)), at }
            } else {
                done.requeued.push(r.id);
                Transition::Release
            };
            r.apply(&change);
            r.revision += 1;
            let lease = format!("{LEASE_ENDS}, lost_leases = {lost}");
            PgStore::write(&mut tx, &r, &lease).await?;
        }
        tx.commit().await.map_err(db)?;
        Ok(done)
    }

    fn events(&self) -> broadcast::Receiver<QueueEvent> {
        self.events.subscribe()
    }
}
