//! The durable job store behind `--data-dir`: accepted jobs and finished results in files, so a
//! restarted server lists its jobs again, serves the same bytes, and starts over the jobs it was
//! solving when it stopped (solves are deterministic, so a job started over converges to the same
//! result).
//!
//! # Layout
//!
//! ```text
//! DIR/hemirad-data.json              {"format": 2}: what wrote the folder
//! DIR/jobs/<id>/upload.bin           the submission (scene and parts), sealed      1. at submit
//! DIR/jobs/<id>/job.json             the record; its presence commits the job       2. at submit, and at
//!                                                                                       every state change
//! DIR/jobs/<id>/snapshot.bin         the final snapshot, sealed                      3. when the job ends,
//! DIR/jobs/<id>/<output>             the default view in every output format          before its final
//!                                    (image.png, image.exr, report.json) as served       job.json
//! DIR/trash/<id>/                    a deleted job, renamed out of jobs/ before its files go
//! DIR/quarantine/<name>/             anything found unreadable at startup, moved aside
//! ```
//!
//! # Atomicity
//!
//! Every file is written whole under a temporary name in its own folder (`.<name>.<n>.tmp`),
//! fsynced, renamed over its final name, and then the folder is fsynced: after a crash a file is
//! either its old version or its new one, never a mix. `job.json` is written after `upload.bin`,
//! so a record never names a submission that is not on disk, and a record in a final state is
//! written only after the results it lists, so a finished job always has them. Sealed files end
//! with a SHA-256 of their contents; result files are checked against the length and SHA-256 that
//! `job.json` records for them, once per file (later reads check that its length and modification
//! time are still those it had when it was checked).
//!
//! A job is deleted by renaming its folder into `trash/` (and fsyncing both folders) before its
//! files are removed: a crash part way leaves either the whole job or a folder in `trash/`, which
//! the next start removes.
//!
//! # Recovery (at startup)
//!
//! Temporary files are partial writes and are deleted; so is whatever `trash/` holds. A folder
//! without a readable, consistent `job.json` is moved to `quarantine/` with a warning (it may be
//! someone's only copy) and startup goes on. The quarantine keeps at most [`QUARANTINE_KEEP`]
//! entries, none older than [`QUARANTINE_MAX_AGE`]: beyond that the oldest are deleted, each with a
//! warning. Finished jobs come back as they were, without their mesh, which is rebuilt from
//! `upload.bin` only if a client asks for a view other than the stored one. Jobs that were queued
//! or running come back queued as their next attempt, in submission order. Expired jobs are
//! deleted, and beyond `--max-jobs` the first-finished jobs are evicted, as in memory. A folder
//! written in format 1 is migrated first (`v1.rs`).
//!
//! # Write failures
//!
//! A failed write (a full disk, an I/O error) refuses the submission that needed it with a 503; a
//! failure while a job runs leaves the job's last good record on disk (so a restart starts it over)
//! and its results in memory. Either marks the store unhealthy, which `/readyz` reports, until a
//! write succeeds again.
//!
//! # Locks
//!
//! Each job has its own lock, held while its folder is written, read for results or deleted: one
//! job's fsyncs never hold up another's writes. The record index is the shared
//! [`RecordIndex`], whose lock is only held for a map operation.

pub(crate) mod files;
mod record;
mod v1;

use super::config::Faults;
use super::job::{Fingerprint, JobId, JobRecord, JobState, Results, SnapshotValues, Source, Transition};
use super::store::{InsertError, Inserted, Persistence, RecordIndex, StoreError, UpdateError};
use crate::output::Format;
use crate::solver::Progress;
use async_trait::async_trait;
use axum::body::Bytes;
use files::{is_temp, sync_dir, write_atomic, Seal};
use record::{DiskRecord, ResultsMeta};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime};

/// The layout version this code writes; format 1 is migrated at startup.
pub const FORMAT: u32 = 2;
const MARKER: &str = "hemirad-data.json";
const JOBS: &str = "jobs";
const TRASH: &str = "trash";
const QUARANTINE: &str = "quarantine";
const RECORD: &str = "job.json";
const UPLOAD: &str = "upload.bin";
const SNAPSHOT: &str = "snapshot.bin";
/// Size of the probe written to see whether a failing data directory works again, bytes.
const PROBE_BYTES: usize = 4096;
/// Least time between two probes of an unhealthy data directory.
const PROBE_INTERVAL: Duration = Duration::from_secs(1);
/// Most entries kept in `quarantine/`: enough to look at what went wrong, not a second store.
pub const QUARANTINE_KEEP: usize = 32;
/// Quarantined entries older than this are deleted at startup.
pub const QUARANTINE_MAX_AGE: Duration = Duration::from_secs(30 * 24 * 3600);

/// What startup found in the data directory.
#[derive(Debug, Default)]
pub struct Recovery {
    /// Jobs loaded (finished and to be started over).
    pub jobs: usize,
    /// Jobs that were queued or running, queued again (oldest first).
    pub requeue: Vec<JobId>,
    /// Folders moved to `quarantine/`, with the reason.
    pub quarantined: Vec<(String, String)>,
    /// Quarantined entries deleted for being too many or too old.
    pub quarantine_pruned: usize,
    /// Temporary files of interrupted writes, deleted.
    pub partial_files: usize,
    /// Finished jobs past their expiry, or beyond `--max-jobs`, deleted.
    pub deleted: usize,
    /// Deletions a crash had interrupted, finished.
    pub trash: usize,
    /// Job folders migrated from format 1.
    pub migrated: usize,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // Every change under these locks is one map operation or a file write: a poisoned lock is
    // still consistent.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// What the store knows of one job's folder, under the job's own lock.
#[derive(Default)]
struct JobFiles {
    /// The results its `job.json` lists.
    results: Option<ResultsMeta>,
    /// Its results could not be written: its final state stays in memory, so a restart runs it again.
    unsaved: bool,
    /// Result files checked against their seal, with the length and modification time they had.
    verified: HashMap<String, (u64, SystemTime)>,
    /// The folder is gone (or going): nothing more is written to it.
    deleted: bool,
}

/// Health of the data directory: the last write failure, until a write succeeds.
#[derive(Default)]
struct Health {
    failure: Option<String>,
    last_probe: Option<Instant>,
}

struct Dirs {
    root: PathBuf,
    jobs: PathBuf,
    trash: PathBuf,
    quarantine: PathBuf,
}

/// The files, shared by the blocking tasks the async methods run.
struct Disk {
    dirs: Dirs,
    index: RecordIndex,
    jobs: Mutex<HashMap<JobId, Arc<Mutex<JobFiles>>>>,
    health: Mutex<Health>,
    faults: Faults,
    /// Result files hashed on read (to check that each is hashed once).
    hashed: std::sync::atomic::AtomicUsize,
}

/// Jobs in memory (a [`RecordIndex`]) and on disk under one folder.
pub struct FileStore {
    disk: Arc<Disk>,
}

#[derive(Serialize, Deserialize)]
struct Marker {
    format: u32,
}

/// A job folder read back at startup.
struct Loaded {
    record: JobRecord,
    results: Option<ResultsMeta>,
}

impl FileStore {
    /// Opens (creating if needed) the data directory `root` for at most `capacity` jobs, migrates
    /// a format-1 folder, and recovers what it holds. Fails only if the folder cannot be created or
    /// written, or was written in a format this code does not know; damaged jobs are quarantined
    /// and reported in [`Recovery`]. Blocking: call from a blocking thread.
    pub fn open(root: &Path, capacity: usize, faults: Faults) -> Result<(FileStore, Recovery), StoreError> {
        let here = |what: &str, e: io::Error| StoreError(format!("{what} {}: {e}", root.display()));
        fs::create_dir_all(root).map_err(|e| here("cannot create the data directory", e))?;
        let dirs = Dirs {
            root: root.to_path_buf(),
            jobs: root.join(JOBS),
            trash: root.join(TRASH),
            quarantine: root.join(QUARANTINE),
        };
        for d in [&dirs.jobs, &dirs.trash, &dirs.quarantine] {
            fs::create_dir_all(d).map_err(|e| here("cannot create a folder in the data directory", e))?;
        }
        let disk = Disk {
            dirs,
            index: RecordIndex::new(capacity),
            jobs: Mutex::new(HashMap::new()),
            health: Mutex::new(Health::default()),
            faults,
            hashed: Default::default(),
        };
        let mut recovery = Recovery::default();
        recovery.partial_files += disk.remove_temp_files(root);
        disk.probe().map_err(|e| here("the data directory is not writable:", e))?;
        disk.check_format(&mut recovery)?;
        disk.recover(&mut recovery).map_err(|e| here("cannot list the jobs in", e))?;
        Ok((FileStore { disk: Arc::new(disk) }, recovery))
    }

    /// Runs `work` on a blocking thread; a panic there fails the operation with `what` (which
    /// names the job) and is logged.
    async fn blocking<T: Send + 'static>(
        &self,
        what: String,
        work: impl FnOnce(&Disk) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, StoreError> {
        let disk = self.disk.clone();
        tokio::task::spawn_blocking(move || {
            if disk.faults.panic_next_storage_task.swap(false, Ordering::SeqCst) {
                panic!("injected fault: a storage task panics");
            }
            work(&disk)
        })
        .await
        .unwrap_or_else(|e| {
            tracing::error!(%what, error = %e, "a storage task failed");
            Err(StoreError(format!("{what}: the storage task failed: {e}")))
        })
    }
}

impl Disk {
    fn job_dir(&self, id: JobId) -> PathBuf {
        self.dirs.jobs.join(id.to_string())
    }

    /// The job's files entry (made if missing).
    fn files(&self, id: JobId) -> Arc<Mutex<JobFiles>> {
        lock(&self.jobs).entry(id).or_default().clone()
    }

    /// Fails writes while the disk-full fault is injected.
    fn check_faults(&self) -> io::Result<()> {
        if self.faults.disk_full.load(Ordering::SeqCst) {
            return Err(io::Error::new(io::ErrorKind::StorageFull, "No space left on device (injected fault)"));
        }
        Ok(())
    }

    /// An atomic write that keeps the health state: a failure marks the store unhealthy, a
    /// success clears it.
    fn write(&self, dir: &Path, name: &str, body: &mut dyn FnMut(&mut dyn Write) -> io::Result<()>) -> io::Result<()> {
        let result = self.check_faults().and_then(|()| write_atomic(dir, name, body));
        let mut h = lock(&self.health);
        match &result {
            Ok(()) => h.failure = None,
            Err(e) => h.failure = Some(format!("cannot write {}: {e}", dir.join(name).display())),
        }
        result
    }

    fn probe(&self) -> io::Result<()> {
        let probe = vec![0u8; PROBE_BYTES];
        self.write(&self.dirs.root, ".probe.tmp", &mut |w| w.write_all(&probe))?;
        fs::remove_file(self.dirs.root.join(".probe.tmp"))
    }

    /// Reads the marker (writing it in a new folder) and migrates a format-1 folder.
    fn check_format(&self, recovery: &mut Recovery) -> Result<(), StoreError> {
        let root = &self.dirs.root;
        let write_marker = || {
            let json = serde_json::to_vec(&Marker { format: FORMAT }).map_err(|e| StoreError(e.to_string()))?;
            self.write(root, MARKER, &mut |w| w.write_all(&json)).map_err(|e| StoreError(e.to_string()))
        };
        let found = match fs::read(root.join(MARKER)) {
            Ok(bytes) => {
                serde_json::from_slice::<Marker>(&bytes)
                    .map_err(|e| StoreError(format!("{}/{MARKER} is not readable: {e}", root.display())))?
                    .format
            }
            Err(e) if e.kind() == io::ErrorKind::NotFound => return write_marker(),
            Err(e) => return Err(StoreError(format!("cannot read the marker of {}: {e}", root.display()))),
        };
        match found {
            FORMAT => Ok(()),
            1 => {
                let (converted, left) = v1::migrate(&self.dirs.jobs)
                    .map_err(|e| StoreError(format!("cannot migrate {} from format 1: {e}", root.display())))?;
                tracing::info!(dir = %root.display(), converted, left, "migrated the data directory from format 1");
                recovery.migrated = converted;
                write_marker()
            }
            other => Err(StoreError(format!(
                "the data directory {} holds format {other}, and this server reads formats 1 and {FORMAT}",
                root.display()
            ))),
        }
    }

    /// Deletes the temporary files of interrupted writes in `dir`; returns how many.
    fn remove_temp_files(&self, dir: &Path) -> usize {
        let Ok(entries) = fs::read_dir(dir) else { return 0 };
        let mut n = 0;
        for e in entries.flatten() {
            let name = e.file_name();
            if is_temp(&name.to_string_lossy()) && e.file_type().is_ok_and(|t| t.is_file()) {
                match fs::remove_file(e.path()) {
                    Ok(()) => {
                        tracing::warn!(file = %e.path().display(), "deleted the temporary file of an interrupted write");
                        n += 1;
                    }
                    Err(err) => tracing::warn!(file = %e.path().display(), %err, "cannot delete a temporary file"),
                }
            }
        }
        n
    }

    fn write_record(&self, dir: &Path, r: &JobRecord, results: Option<&ResultsMeta>) -> io::Result<()> {
        let json = serde_json::to_vec_pretty(&DiskRecord::of(r, results)).map_err(io::Error::other)?;
        self.write(dir, RECORD, &mut |w| w.write_all(&json))
    }

    /// Writes the job's newest record to disk, unless its folder is gone, or the record is final
    /// and the results it should list could not be written.
    fn persist(&self, id: JobId) {
        let files = self.files(id);
        let f = lock(&files);
        let Some(r) = self.index.get(id) else { return };
        if f.deleted || (f.unsaved && r.state.is_terminal()) {
            return;
        }
        if let Err(e) = self.write_record(&self.job_dir(id), &r, f.results.as_ref()) {
            tracing::error!(job = %id, error = %e, "cannot write the job's record; the data directory is unhealthy");
        }
    }

    /// Deletes a job's folder: renamed into `trash/` first, so that a crash part way leaves no
    /// half-deleted job behind, then emptied.
    fn delete_dir(&self, id: JobId) {
        let files = self.files(id);
        let mut f = lock(&files);
        f.deleted = true;
        lock(&self.jobs).remove(&id);
        let (dir, trash) = (self.job_dir(id), self.dirs.trash.join(id.to_string()));
        match fs::rename(&dir, &trash) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::NotFound => return,
            Err(e) => {
                tracing::warn!(job = %id, error = %e, "cannot move the job's files aside to delete them");
                return;
            }
        }
        if let Err(e) = sync_dir(&self.dirs.jobs).and_then(|()| sync_dir(&self.dirs.trash)) {
            tracing::warn!(job = %id, error = %e, "cannot sync the data directory after a deletion");
        }
        self.empty_trash(&trash);
    }

    /// Removes a folder in `trash/` file by file (job folders hold no subfolders).
    fn empty_trash(&self, dir: &Path) {
        let result = (|| {
            for e in fs::read_dir(dir)?.flatten() {
                fs::remove_file(e.path())?;
                if self.faults.crash_mid_delete.load(Ordering::SeqCst) {
                    // As a crash would leave it: the rest stays for the next start.
                    return Ok(());
                }
            }
            fs::remove_dir(dir)
        })();
        if let Err(e) = result {
            tracing::warn!(folder = %dir.display(), error = %e, "cannot delete a deleted job's files; the next start tries again");
        }
    }

    /// Moves an unreadable job folder aside, naming it after itself (with a number if taken) and
    /// dating it now, so that pruning goes by when it was set aside.
    fn quarantine(&self, path: &Path, reason: &str, recovery: &mut Recovery) {
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let mut dest = self.dirs.quarantine.join(&name);
        let mut n = 1;
        while dest.exists() {
            dest = self.dirs.quarantine.join(format!("{name}-{n}"));
            n += 1;
        }
        match fs::rename(path, &dest) {
            Ok(()) => {
                let _ = sync_dir(&self.dirs.jobs);
                let _ = fs::File::open(&dest).and_then(|f| f.set_modified(SystemTime::now()));
                tracing::warn!(from = %path.display(), to = %dest.display(), %reason, "moved an unreadable job aside");
            }
            Err(e) => tracing::warn!(path = %path.display(), %reason, error = %e, "skipped an unreadable job"),
        }
        recovery.quarantined.push((name, reason.to_owned()));
    }

    /// Deletes quarantined entries older than [`QUARANTINE_MAX_AGE`], then the oldest beyond
    /// [`QUARANTINE_KEEP`].
    fn prune_quarantine(&self, recovery: &mut Recovery) {
        let Ok(entries) = fs::read_dir(&self.dirs.quarantine) else { return };
        let mut dated: Vec<(SystemTime, PathBuf)> = entries
            .flatten()
            .map(|e| (e.metadata().and_then(|m| m.modified()).unwrap_or(SystemTime::UNIX_EPOCH), e.path()))
            .collect();
        dated.sort();
        let now = SystemTime::now();
        let excess = dated.len().saturating_sub(QUARANTINE_KEEP);
        for (i, (when, path)) in dated.iter().enumerate() {
            let too_old = now.duration_since(*when).is_ok_and(|age| age > QUARANTINE_MAX_AGE);
            if i >= excess && !too_old {
                continue;
            }
            let removed = if path.is_dir() { fs::remove_dir_all(path) } else { fs::remove_file(path) };
            match removed {
                Ok(()) => {
                    recovery.quarantine_pruned += 1;
                    tracing::warn!(
                        path = %path.display(),
                        why = if too_old { "older than the quarantine's age limit" } else { "beyond the quarantine's count limit" },
                        "deleted a quarantined entry"
                    );
                }
                Err(e) => tracing::warn!(path = %path.display(), error = %e, "cannot delete a quarantined entry"),
            }
        }
    }

    /// Reads one job folder: its record and the results it lists (dropped if a file is missing or
    /// of the wrong length, so that views are made again).
    fn load(&self, dir: &Path, recovery: &mut Recovery) -> Result<Loaded, String> {
        let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let id = JobId::parse(&name).ok_or_else(|| "the folder name is not a job id".to_string())?;
        if !dir.is_dir() {
            return Err("not a folder".into());
        }
        recovery.partial_files += self.remove_temp_files(dir);
        let bytes = match fs::read(dir.join(RECORD)) {
            Ok(b) => b,
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                return Err(format!("it has no {RECORD} (the submission was interrupted before it was accepted)"))
            }
            Err(e) => return Err(format!("cannot read {RECORD}: {e}")),
        };
        let disk: DiskRecord = serde_json::from_slice(&bytes).map_err(|e| format!("{RECORD}: {e}"))?;
        let (record, mut results) = disk.record().map_err(|e| format!("{RECORD}: {e}"))?;
        if record.id != id {
            return Err(format!("{RECORD} names job {}, not {id}", record.id));
        }
        if !record.state.is_terminal() && !dir.join(UPLOAD).is_file() {
            return Err(format!("the job is unfinished and its {UPLOAD} is missing"));
        }
        let complete = results.as_ref().is_none_or(|meta| {
            meta.files.iter().all(|(file, seal)| fs::metadata(dir.join(file)).is_ok_and(|m| m.len() == seal.bytes))
        });
        if !complete {
            tracing::warn!(job = %id, "a stored result is missing or damaged; views are rebuilt from the scene");
            results = None;
        }
        Ok(Loaded { record, results })
    }

    /// Adds a loaded job to the index; a second job with the same key loses the key.
    fn admit(&self, mut record: JobRecord) -> Result<Arc<JobRecord>, InsertError> {
        match self.index.add(record.clone(), false) {
            Err(InsertError::KeyTaken { existing, .. }) => {
                tracing::warn!(job = %record.id, %existing, "two jobs on disk share an idempotency key; the later one loses it");
                record.idempotency = None;
                self.index.add(record, false).map(|a| a.record)
            }
            other => other.map(|a| a.record),
        }
    }

    fn recover(&self, recovery: &mut Recovery) -> io::Result<()> {
        for e in fs::read_dir(&self.dirs.trash)?.flatten() {
            self.empty_trash(&e.path());
            recovery.trash += 1;
        }
        let mut dirs: Vec<PathBuf> = fs::read_dir(&self.dirs.jobs)?.flatten().map(|e| e.path()).collect();
        dirs.sort();
        let now = SystemTime::now();
        for dir in dirs {
            let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if is_temp(&name) && dir.is_file() {
                let _ = fs::remove_file(&dir);
                recovery.partial_files += 1;
                continue;
            }
            let Loaded { mut record, results } = match self.load(&dir, recovery) {
                Ok(l) => l,
                Err(reason) => {
                    self.quarantine(&dir, &reason, recovery);
                    continue;
                }
            };
            let id = record.id;
            if record.state.is_terminal() && record.expires.is_some_and(|t| t <= now) {
                self.delete_dir(id);
                recovery.deleted += 1;
                continue;
            }
            let restart = !record.state.is_terminal();
            if restart {
                record.restart();
            }
            if let Err(e) = self.admit(record) {
                self.quarantine(&dir, &e.to_string(), recovery);
                continue;
            }
            lock(&self.files(id)).results = results;
            if restart {
                self.persist(id);
                recovery.requeue.push(id);
            }
            recovery.jobs += 1;
        }
        while let Some(id) = self.index.over_capacity() {
            self.index.remove(id);
            self.delete_dir(id);
            recovery.deleted += 1;
            recovery.jobs -= 1;
        }
        self.prune_quarantine(recovery);
        Ok(())
    }

    fn insert(&self, job: JobRecord, source: &Source) -> Result<Inserted, InsertError> {
        // Refuse before writing what could not be kept.
        self.index.check_key(&job)?;
        let (id, dir) = (job.id, self.job_dir(job.id));
        let written = (|| {
            self.check_faults()?;
            fs::create_dir(&dir)?;
            sync_dir(&self.dirs.jobs)?;
            self.write(&dir, UPLOAD, &mut |w| files::write_source(w, source))?;
            self.write_record(&dir, &job, None)
        })();
        if let Err(e) = written {
            self.delete_dir(id);
            let msg = format!("cannot write job {id} to {}: {e}", dir.display());
            lock(&self.health).failure = Some(msg.clone());
            return Err(StoreError(msg).into());
        }
        match self.index.add(job, true) {
            Ok(inserted) => {
                for &evicted in &inserted.evicted {
                    self.delete_dir(evicted);
                }
                Ok(inserted)
            }
            Err(e) => {
                self.delete_dir(id);
                Err(e)
            }
        }
    }

    fn put_results(&self, id: JobId, results: &Results) -> Result<(), StoreError> {
        let files = self.files(id);
        let mut f = lock(&files);
        if f.deleted || self.index.get(id).is_none() {
            return Ok(());
        }
        let dir = self.job_dir(id);
        let written = (|| {
            self.write(&dir, SNAPSHOT, &mut |w| files::write_snapshot(w, &results.snapshot.values))?;
            for (format, bytes) in &results.files {
                self.write(&dir, format.file_name(), &mut |w| w.write_all(bytes))?;
            }
            io::Result::Ok(())
        })();
        match written {
            Ok(()) => {
                let files = results.files.iter().map(|(f, b)| (f.file_name().to_owned(), Seal::of(b))).collect();
                f.results = Some(ResultsMeta { snapshot: results.snapshot.version, files });
                Ok(())
            }
            Err(e) => {
                f.unsaved = true;
                Err(StoreError(format!("cannot write the results of job {id} to {}: {e}", dir.display())))
            }
        }
    }

    /// A stored result, checked against its seal on first read.
    fn result(&self, id: JobId, format: Format) -> Result<Option<Bytes>, StoreError> {
        let files = self.files(id);
        let mut f = lock(&files);
        let name = format.file_name();
        let Some(seal) = f.results.as_ref().and_then(|m| m.files.get(name)).cloned() else { return Ok(None) };
        let path = self.job_dir(id).join(name);
        let stamp = |m: &fs::Metadata| (m.len(), m.modified().unwrap_or(SystemTime::UNIX_EPOCH));
        let read = fs::metadata(&path).and_then(|m| Ok((stamp(&m), fs::read(&path)?)));
        let (seen, bytes) = match read {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!(job = %id, file = name, error = %e, "cannot read a stored result; rebuilding the view instead");
                return Ok(None);
            }
        };
        if f.verified.get(name) != Some(&seen) {
            self.hashed.fetch_add(1, Ordering::Relaxed);
            if Seal::of(&bytes) != seal {
                tracing::warn!(job = %id, file = name, "a stored result does not match its seal; rebuilding the view instead");
                f.verified.remove(name);
                return Ok(None);
            }
            f.verified.insert(name.to_owned(), seen);
        }
        Ok(Some(Bytes::from(bytes)))
    }

    fn read_file(&self, id: JobId, name: &str) -> Result<Option<Vec<u8>>, StoreError> {
        if self.index.get(id).is_none() {
            return Ok(None);
        }
        match fs::read(self.job_dir(id).join(name)) {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(StoreError(format!("job {id}: cannot read {name}: {e}"))),
        }
    }

    fn health(&self) -> Result<(), StoreError> {
        let due = {
            let mut h = lock(&self.health);
            if h.failure.is_none() {
                return Ok(());
            }
            let due = h.last_probe.is_none_or(|t| t.elapsed() >= PROBE_INTERVAL);
            if due {
                h.last_probe = Some(Instant::now());
            }
            due
        };
        if due && self.probe().is_ok() {
            tracing::info!("the data directory takes writes again");
            return Ok(());
        }
        match &lock(&self.health).failure {
            Some(f) => Err(StoreError(f.clone())),
            None => Ok(()),
        }
    }
}

#[async_trait]
impl Persistence for FileStore {
    async fn insert(&self, job: JobRecord, submission: Source) -> Result<Inserted, InsertError> {
        let what = format!("writing job {}", job.id);
        let disk = self.disk.clone();
        let inserted = tokio::task::spawn_blocking(move || disk.insert(job, &submission)).await;
        inserted.unwrap_or_else(|e| {
            tracing::error!(%what, error = %e, "a storage task failed");
            Err(StoreError(format!("{what}: the storage task failed: {e}")).into())
        })
    }

    async fn get(&self, id: JobId) -> Result<Option<Arc<JobRecord>>, StoreError> {
        Ok(self.disk.index.get(id))
    }

    async fn find_key(&self, key: &str) -> Result<Option<(JobId, Fingerprint)>, StoreError> {
        Ok(self.disk.index.find_key(key))
    }

    async fn list(&self, state: Option<JobState>, limit: usize) -> Result<Vec<Arc<JobRecord>>, StoreError> {
        Ok(self.disk.index.list(state, limit))
    }

    async fn count(&self) -> Result<[usize; JobState::ALL.len()], StoreError> {
        Ok(self.disk.index.count())
    }

    async fn queued(&self) -> Result<Vec<Arc<JobRecord>>, StoreError> {
        Ok(self.disk.index.queued())
    }

    async fn record_state(&self, id: JobId, expected: u64, change: Transition) -> Result<Arc<JobRecord>, UpdateError> {
        let durable = !matches!(change, Transition::Release);
        let r = self.disk.index.update(id, expected, |r| r.apply(&change))?;
        if durable {
            self.blocking(format!("recording the state of job {id}"), move |d| {
                d.persist(id);
                Ok(())
            })
            .await?;
        }
        Ok(r)
    }

    async fn record_progress(
        &self,
        id: JobId,
        expected: u64,
        progress: Progress,
        snapshot: u64,
    ) -> Result<Arc<JobRecord>, UpdateError> {
        // In memory only: a restart starts the job over.
        self.disk.index.update(id, expected, |r| {
            r.progress = progress;
            r.snapshot = snapshot;
        })
    }

    async fn release(&self, id: JobId, expected: u64, _at: SystemTime) -> Result<Arc<JobRecord>, UpdateError> {
        // On disk the job stays as it was last written, queued or running: the next start runs it.
        self.record_state(id, expected, Transition::Release).await
    }

    async fn put_results(&self, id: JobId, results: &Results) -> Result<(), StoreError> {
        let results = results.clone();
        self.blocking(format!("writing the results of job {id}"), move |d| d.put_results(id, &results)).await
    }

    async fn result(&self, id: JobId, format: Format) -> Result<Option<Bytes>, StoreError> {
        self.blocking(format!("reading the {} of job {id}", format.file_name()), move |d| d.result(id, format)).await
    }

    async fn final_snapshot(&self, id: JobId) -> Result<Option<SnapshotValues>, StoreError> {
        self.blocking(format!("reading the snapshot of job {id}"), move |d| {
            let Some(bytes) = d.read_file(id, SNAPSHOT)? else { return Ok(None) };
            files::read_snapshot(&bytes).map(Some).map_err(|e| StoreError(format!("job {id}: {SNAPSHOT}: {e}")))
        })
        .await
    }

    async fn submission(&self, id: JobId) -> Result<Option<Source>, StoreError> {
        self.blocking(format!("reading the submission of job {id}"), move |d| {
            let Some(bytes) = d.read_file(id, UPLOAD)? else { return Ok(None) };
            files::read_source(&Bytes::from(bytes))
                .map(Some)
                .map_err(|e| StoreError(format!("job {id}: {UPLOAD}: {e}")))
        })
        .await
    }

    async fn remove(&self, id: JobId) -> Result<Option<Arc<JobRecord>>, StoreError> {
        let Some(r) = self.disk.index.remove(id) else { return Ok(None) };
        self.blocking(format!("deleting job {id}"), move |d| {
            d.delete_dir(id);
            Ok(())
        })
        .await?;
        Ok(Some(r))
    }

    async fn expire(&self, now: SystemTime) -> Result<Vec<JobId>, StoreError> {
        let gone = self.disk.index.expire(now);
        if !gone.is_empty() {
            let ids = gone.clone();
            self.blocking(format!("deleting {} expired jobs", ids.len()), move |d| {
                ids.iter().for_each(|&id| d.delete_dir(id));
                Ok(())
            })
            .await?;
        }
        Ok(gone)
    }

    async fn health(&self) -> Result<(), StoreError> {
        self.blocking("probing the data directory".into(), |d| d.health()).await
    }
}

#[cfg(test)]
mod tests;
