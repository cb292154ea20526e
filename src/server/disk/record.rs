//! `job.json`: a job's record in a shape of its own, so that the internal types can change while
//! the files stay readable.

use super::super::job::{Fingerprint, JobId, JobRecord, JobState, SceneSummary};
use super::files::{nanos, stop_from_name, Seal};
use super::FORMAT;
use crate::settings::Settings;
use crate::solver::Progress;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

fn unix_ns(t: SystemTime) -> u64 {
    nanos(t.duration_since(UNIX_EPOCH).unwrap_or_default())
}

fn from_unix_ns(ns: u64) -> SystemTime {
    UNIX_EPOCH + Duration::from_nanos(ns)
}

/// The stored results of a finished job.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub(super) struct ResultsMeta {
    /// The snapshot version they show.
    pub snapshot: u64,
    /// By file name (each output format's [`file_name`](crate::output::Format::file_name)).
    pub files: BTreeMap<String, Seal>,
}

#[derive(Serialize, Deserialize)]
struct DiskScene {
    file: String,
    triangles: usize,
    elements: usize,
    patches: usize,
    emitters: usize,
    cameras: usize,
    width: usize,
    height: usize,
    warnings: Vec<String>,
}

#[derive(Serialize, Deserialize)]
struct DiskProgress {
    shots: u64,
    /// `null` when not finite (JSON has no NaN).
    unshot_fraction: Option<f64>,
    elapsed_ns: u64,
    elements: usize,
}

#[derive(Serialize, Deserialize)]
struct DiskKey {
    key: String,
    fingerprint: String,
}

#[derive(Serialize, Deserialize)]
pub(super) struct DiskRecord {
    pub format: u32,
    id: String,
    revision: u64,
    attempt: u32,
    state: String,
    /// The settings in force, in [`Settings`]' own serde form (the API's names; a format-1 record's
    /// subset reads as the same settings).
    settings: Settings,
    scene: DiskScene,
    /// Times in nanoseconds since the Unix epoch.
    created_ns: u64,
    started_ns: Option<u64>,
    finished_ns: Option<u64>,
    expires_ns: Option<u64>,
    retention_ns: u64,
    progress: DiskProgress,
    snapshot: u64,
    stop: Option<String>,
    reason: Option<String>,
    request_id: Option<String>,
    idempotency: Option<DiskKey>,
    results: Option<ResultsMeta>,
}

impl DiskRecord {
    pub fn of(r: &JobRecord, results: Option<&ResultsMeta>) -> Self {
        let s = &r.scene;
        DiskRecord {
            format: FORMAT,
            id: r.id.to_string(),
            revision: r.revision,
            attempt: r.attempt,
            state: r.state.as_str().to_owned(),
            settings: r.settings.clone(),
            scene: DiskScene {
                file: s.file.clone(),
                triangles: s.triangles,
                elements: s.elements,
                patches: s.patches,
                emitters: s.emitters,
                cameras: s.cameras,
                width: s.width,
                height: s.height,
                warnings: s.warnings.clone(),
            },
            created_ns: unix_ns(r.created),
            started_ns: r.started.map(unix_ns),
            finished_ns: r.finished.map(unix_ns),
            expires_ns: r.expires.map(unix_ns),
            retention_ns: nanos(r.retention),
            progress: DiskProgress {
                shots: r.progress.shots,
                unshot_fraction: Some(r.progress.unshot_fraction).filter(|u| u.is_finite()),
                elapsed_ns: nanos(r.progress.elapsed),
                elements: r.progress.elements,
            },
            snapshot: r.snapshot,
            stop: r.stop.map(|s| s.as_str().to_owned()),
            reason: r.reason.clone(),
            request_id: r.request_id.clone(),
            idempotency: r
                .idempotency
                .as_ref()
                .map(|(key, fp)| DiskKey { key: key.clone(), fingerprint: hex::encode(fp) }),
            results: results.cloned(),
        }
    }

    pub fn record(self) -> Result<(JobRecord, Option<ResultsMeta>), String> {
        if self.format != FORMAT {
            return Err(format!("format {} is not {FORMAT}", self.format));
        }
        let id = JobId::parse(&self.id).ok_or_else(|| format!("id {:?} is not a UUID", self.id))?;
        let state = JobState::parse(&self.state).ok_or_else(|| format!("unknown state {:?}", self.state))?;
        let stop = match &self.stop {
            None => None,
            Some(s) => Some(stop_from_name(s)?),
        };
        let idempotency = match self.idempotency {
            None => None,
            Some(k) => {
                let mut fp: Fingerprint = [0; 32];
                hex::decode_to_slice(&k.fingerprint, &mut fp)
                    .map_err(|e| format!("the idempotency fingerprint is not 64 hex digits: {e}"))?;
                Some((k.key, fp))
            }
        };
        let s = self.scene;
        let record = JobRecord {
            id,
            revision: self.revision,
            state,
            settings: self.settings,
            scene: SceneSummary {
                file: s.file,
                triangles: s.triangles,
                elements: s.elements,
                patches: s.patches,
                emitters: s.emitters,
                cameras: s.cameras,
                width: s.width,
                height: s.height,
                warnings: s.warnings,
            },
            created: from_unix_ns(self.created_ns),
            started: self.started_ns.map(from_unix_ns),
            finished: self.finished_ns.map(from_unix_ns),
            expires: self.expires_ns.map(from_unix_ns),
            retention: Duration::from_nanos(self.retention_ns),
            progress: Progress {
                shots: self.progress.shots,
                unshot_fraction: self.progress.unshot_fraction.unwrap_or(f64::NAN),
                elapsed: Duration::from_nanos(self.progress.elapsed_ns),
                elements: self.progress.elements,
            },
            snapshot: self.snapshot,
            stop,
            reason: self.reason,
            request_id: self.request_id,
            idempotency,
            attempt: self.attempt,
        };
        Ok((record, self.results))
    }
}
