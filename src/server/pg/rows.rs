//! A job's row in `hemirad_jobs` and its [`JobRecord`]: the columns read, the ones a change
//! writes, and the JSON shapes of the two composite columns.

use super::super::disk::files::{nanos, stop_from_name};
use super::super::job::{Fingerprint, JobId, JobRecord, JobState, SceneSummary};
use super::super::store::StoreError;
use crate::settings::Settings;
use crate::solver::Progress;
use serde::{Deserialize, Serialize};
use sqlx::postgres::{PgArguments, PgRow};
use sqlx::query::Query;
use sqlx::{Postgres, Row};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use uuid::Uuid;

/// The columns [`record`] reads, in a `SELECT` or a `RETURNING`.
pub(super) const COLUMNS: &str = "id, state, revision, attempt, settings, scene, created_ns, started_ns, finished_ns, \
     expires_ns, retention_ns, shots, unshot_fraction, elapsed_ns, elements, snapshot, stop, reason, request_id, \
     idempotency_key, idempotency_fp";

/// What a change of the record writes (the rest is fixed at submission): `$1` is the id, the
/// record's mutable fields follow from `$2` as [`bind_change`] binds them.
pub(super) const CHANGE: &str = "state = $2, revision = $3, attempt = $4, started_ns = $5, finished_ns = $6, \
     expires_ns = $7, shots = $8, unshot_fraction = $9, elapsed_ns = $10, elements = $11, snapshot = $12, \
     stop = $13, reason = $14";

/// The scene summary's stored shape.
#[derive(Serialize, Deserialize)]
struct PgScene {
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

fn db(e: impl std::fmt::Display) -> StoreError {
    StoreError(format!("the database: {e}"))
}

/// A count or revision as PostgreSQL's `bigint` (every one we store is far below 2⁶³).
pub(super) fn big(n: u64) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}

pub(super) fn unsigned(n: i64) -> u64 {
    u64::try_from(n).unwrap_or(0)
}

pub(super) fn unix_ns(t: SystemTime) -> i64 {
    big(nanos(t.duration_since(UNIX_EPOCH).unwrap_or_default()))
}

fn time(ns: i64) -> SystemTime {
    UNIX_EPOCH + Duration::from_nanos(unsigned(ns))
}

pub(super) fn uuid(id: JobId) -> Uuid {
    id.uuid()
}

/// The record a row of [`COLUMNS`] holds.
pub(super) fn record(row: &PgRow) -> Result<JobRecord, StoreError> {
    let get_err = |e: sqlx::Error| db(format!("a job row does not read: {e}"));
    let state: String = row.try_get("state").map_err(get_err)?;
    let state = JobState::parse(&state).ok_or_else(|| db(format!("unknown state {state:?}")))?;
    let settings: serde_json::Value = row.try_get("settings").map_err(get_err)?;
    let settings: Settings = serde_json::from_value(settings).map_err(|e| db(format!("stored settings: {e}")))?;
    let scene: serde_json::Value = row.try_get("scene").map_err(get_err)?;
    let s: PgScene = serde_json::from_value(scene).map_err(|e| db(format!("stored scene: {e}")))?;
    let stop: Option<String> = row.try_get("stop").map_err(get_err)?;
    let stop = stop.map(|s| stop_from_name(&s)).transpose().map_err(db)?;
    let key: Option<String> = row.try_get("idempotency_key").map_err(get_err)?;
    let fp: Option<Vec<u8>> = row.try_get("idempotency_fp").map_err(get_err)?;
    let idempotency = match (key, fp) {
        (Some(k), Some(fp)) => {
            let fp: Fingerprint = fp.try_into().map_err(|_| db("an idempotency fingerprint is not 32 bytes"))?;
            Some((k, fp))
        }
        _ => None,
    };
    let ns = |c: &str| row.try_get::<Option<i64>, _>(c).map(|t| t.map(time)).map_err(get_err);
    Ok(JobRecord {
        id: JobId::from_uuid(row.try_get("id").map_err(get_err)?),
        revision: unsigned(row.try_get("revision").map_err(get_err)?),
        state,
        settings,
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
        created: time(row.try_get("created_ns").map_err(get_err)?),
        started: ns("started_ns")?,
        finished: ns("finished_ns")?,
        expires: ns("expires_ns")?,
        retention: Duration::from_nanos(unsigned(row.try_get("retention_ns").map_err(get_err)?)),
        progress: Progress {
            shots: unsigned(row.try_get("shots").map_err(get_err)?),
            unshot_fraction: row.try_get("unshot_fraction").map_err(get_err)?,
            elapsed: Duration::from_nanos(unsigned(row.try_get("elapsed_ns").map_err(get_err)?)),
            elements: unsigned(row.try_get("elements").map_err(get_err)?) as usize,
        },
        snapshot: unsigned(row.try_get("snapshot").map_err(get_err)?),
        stop,
        reason: row.try_get("reason").map_err(get_err)?,
        request_id: row.try_get("request_id").map_err(get_err)?,
        idempotency,
        attempt: u32::try_from(row.try_get::<i32, _>("attempt").map_err(get_err)?).unwrap_or(0),
    })
}

/// Binds the id and [`CHANGE`]'s values of `r`.
pub(super) fn bind_change<'q>(q: Query<'q, Postgres, PgArguments>, r: &JobRecord) -> Query<'q, Postgres, PgArguments> {
    q.bind(uuid(r.id))
        .bind(r.state.as_str())
        .bind(big(r.revision))
        .bind(i32::try_from(r.attempt).unwrap_or(i32::MAX))
        .bind(r.started.map(unix_ns))
        .bind(r.finished.map(unix_ns))
        .bind(r.expires.map(unix_ns))
        .bind(big(r.progress.shots))
        .bind(r.progress.unshot_fraction)
        .bind(big(nanos(r.progress.elapsed)))
        .bind(big(r.progress.elements as u64))
        .bind(big(r.snapshot))
        .bind(r.stop.map(|s| s.as_str()))
        .bind(r.reason.clone())
}

/// The `INSERT` of a new job.
pub(super) const INSERT: &str = "INSERT INTO hemirad_jobs (id, state, revision, attempt, started_ns, finished_ns, \
     expires_ns, shots, unshot_fraction, elapsed_ns, elements, snapshot, stop, reason, settings, scene, created_ns, \
     retention_ns, request_id, idempotency_key, idempotency_fp) \
     VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18, $19, $20, $21)";

/// Binds a new job's values for [`INSERT`].
pub(super) fn bind_insert<'q>(r: &JobRecord) -> Result<Query<'q, Postgres, PgArguments>, StoreError> {
    let s = &r.scene;
    let scene = PgScene {
        file: s.file.clone(),
        triangles: s.triangles,
        elements: s.elements,
        patches: s.patches,
        emitters: s.emitters,
        cameras: s.cameras,
        width: s.width,
        height: s.height,
        warnings: s.warnings.clone(),
    };
    let scene = serde_json::to_value(scene).map_err(db)?;
    let settings = serde_json::to_value(&r.settings).map_err(db)?;
    Ok(bind_change(sqlx::query(INSERT), r)
        .bind(settings)
        .bind(scene)
        .bind(unix_ns(r.created))
        .bind(big(nanos(r.retention)))
        .bind(r.request_id.clone())
        .bind(r.idempotency.as_ref().map(|(k, _)| k.clone()))
        .bind(r.idempotency.as_ref().map(|(_, fp)| fp.to_vec())))
}
