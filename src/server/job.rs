//! What the service knows about a job: its id, its state machine, its record and its snapshots.
//!
//! These are internal types; the JSON the API shows is built from them in [`super::wire`], so the
//! wire format can stay put while these change.

use crate::color::{Irradiance, Radiosity};
use crate::model::Model;
use crate::output::Format;
use crate::settings::Settings;
use crate::solver::{Energy, Progress, StopReason};
use axum::body::Bytes;
use std::sync::Arc;
use std::time::{Duration, SystemTime};
use uuid::Uuid;

/// A job's id: a UUIDv7, so ids sort by submission time.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct JobId(Uuid);

impl JobId {
    pub fn new() -> Self {
        JobId(Uuid::now_v7())
    }

    /// Parses the text form; anything that is not a UUID names no job.
    pub fn parse(s: &str) -> Option<JobId> {
        Uuid::try_parse(s).ok().map(JobId)
    }

    /// The UUID, as a database column holds it.
    pub fn uuid(self) -> Uuid {
        self.0
    }

    pub fn from_uuid(id: Uuid) -> JobId {
        JobId(id)
    }
}

impl Default for JobId {
    fn default() -> Self {
        JobId::new()
    }
}

impl std::fmt::Display for JobId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.as_hyphenated().fmt(f)
    }
}

/// The state machine: `queued → running → converged | stopped | cancelled | failed`, and
/// `queued → cancelled`. The last four are terminal.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum JobState {
    Queued,
    Running,
    /// The unshot power fell below the threshold.
    Converged,
    /// A shot or time limit ended the solve first.
    Stopped,
    Cancelled,
    Failed,
}

impl JobState {
    pub const ALL: [JobState; 6] = [
        JobState::Queued,
        JobState::Running,
        JobState::Converged,
        JobState::Stopped,
        JobState::Cancelled,
        JobState::Failed,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Converged => "converged",
            JobState::Stopped => "stopped",
            JobState::Cancelled => "cancelled",
            JobState::Failed => "failed",
        }
    }

    pub fn parse(s: &str) -> Option<JobState> {
        JobState::ALL.into_iter().find(|st| st.as_str() == s)
    }

    pub fn is_terminal(self) -> bool {
        !matches!(self, JobState::Queued | JobState::Running)
    }

    /// The terminal state a solve's stop reason leads to.
    pub fn from_stop(stop: StopReason) -> JobState {
        match stop {
            StopReason::Converged => JobState::Converged,
            StopReason::MaxShots | StopReason::TimeLimit => JobState::Stopped,
            StopReason::Cancelled => JobState::Cancelled,
            StopReason::NotFinite => JobState::Failed,
        }
    }
}

/// What the import and meshing found, fixed at submission.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneSummary {
    /// The upload's name as used in messages.
    pub file: String,
    pub triangles: usize,
    pub elements: usize,
    pub patches: usize,
    pub emitters: usize,
    pub cameras: usize,
    /// Image size, pixels.
    pub width: usize,
    pub height: usize,
    pub warnings: Vec<String>,
}

impl SceneSummary {
    pub fn of(prepared: &crate::pipeline::Prepared, file: &str) -> Self {
        SceneSummary {
            file: file.to_owned(),
            triangles: prepared.triangles,
            elements: prepared.model.mesh.elements.len(),
            patches: prepared.model.mesh.patches.len(),
            emitters: prepared.emitters,
            cameras: prepared.cameras,
            width: prepared.width,
            height: prepared.height,
            warnings: prepared.warnings.clone(),
        }
    }
}

/// A SHA-256 of what was submitted (media type, query and body), to recognise a repeated submission.
pub type Fingerprint = [u8; 32];

/// Everything stored about a job apart from its mesh and snapshots.
#[derive(Clone, Debug)]
pub struct JobRecord {
    pub id: JobId,
    /// Bumped by the store on every change: the job's `ETag` and its event ids. It never names two
    /// versions of a job, even across restarts: an attempt's revisions count up from
    /// [`attempt_base`]`(attempt)`, and a job started over after a restart moves to the next
    /// attempt's range (its progress revisions of the last attempt were never written down).
    pub revision: u64,
    pub state: JobState,
    /// The settings in force (defaults and server limits applied).
    pub settings: Settings,
    pub scene: SceneSummary,
    pub created: SystemTime,
    pub started: Option<SystemTime>,
    pub finished: Option<SystemTime>,
    /// When a finished job's results will be deleted.
    pub expires: Option<SystemTime>,
    /// How long results stay after the job finishes.
    pub retention: Duration,
    /// Progress of the latest snapshot (zero before the solve starts).
    pub progress: Progress,
    /// Version of the latest snapshot; 0 while there is none.
    pub snapshot: u64,
    pub stop: Option<StopReason>,
    /// Why the job failed or was cancelled, for people.
    pub reason: Option<String>,
    /// The `x-request-id` of the submission, for finding it in logs.
    pub request_id: Option<String>,
    pub idempotency: Option<(String, Fingerprint)>,
    /// How many times a restarted server has started this job over (0: never). Part of image
    /// validators, so a snapshot of one attempt is never taken for the same-numbered one of another.
    pub attempt: u32,
}

/// The first revision of attempt `attempt`: attempts get 2³² revisions each (at a few changes a
/// second, centuries).
pub fn attempt_base(attempt: u32) -> u64 {
    u64::from(attempt) << 32
}

/// Why a job a client cancelled ended.
pub const CANCEL_REASON: &str = "cancelled by request";

/// Why a job that a server stopped for shutdown, and that no store keeps for later, ended.
pub const SHUTDOWN_REASON: &str = "the server shut down";

/// A change of a job's state, as every store applies it ([`JobRecord::apply`]).
#[derive(Clone, Debug, PartialEq)]
pub enum Transition {
    /// A worker took the job.
    Start { at: SystemTime },
    /// The job reached a terminal state; its results (if it has any) were stored first.
    Finish { state: JobState, stop: Option<StopReason>, reason: Option<String>, at: SystemTime },
    /// The server stopped running the job before it finished (shutdown) and gives it back to the
    /// queue, for the next start or another worker.
    Release,
}

impl JobRecord {
    /// Applies `t` (the store bumps the revision).
    pub fn apply(&mut self, t: &Transition) {
        match t {
            Transition::Start { at } => {
                self.state = JobState::Running;
                self.started = Some(*at);
            }
            Transition::Finish { state, stop, reason, at } => {
                self.state = *state;
                self.stop = *stop;
                self.reason = reason.clone();
                self.finished = Some(*at);
                self.expires = Some(*at + self.retention);
            }
            Transition::Release => self.start_over(),
        }
    }

    /// Back to the queue, as submitted: solves are deterministic, so a job run again from its
    /// scene converges to the same result.
    fn start_over(&mut self) {
        self.state = JobState::Queued;
        self.started = None;
        self.progress =
            Progress { shots: 0, unshot_fraction: 1.0, elapsed: Duration::ZERO, elements: self.scene.elements };
        self.snapshot = 0;
        self.stop = None;
        self.reason = None;
    }

    /// A job a previous process left unfinished, queued again as its next attempt.
    pub fn restart(&mut self) {
        self.start_over();
        self.attempt += 1;
        self.revision = self.revision.max(attempt_base(self.attempt));
    }

    pub fn new(settings: Settings, scene: SceneSummary, retention: Duration) -> Self {
        let elements = scene.elements;
        JobRecord {
            id: JobId::new(),
            revision: 0,
            state: JobState::Queued,
            settings,
            scene,
            created: SystemTime::now(),
            started: None,
            finished: None,
            expires: None,
            retention,
            progress: Progress { shots: 0, unshot_fraction: 1.0, elapsed: Duration::ZERO, elements },
            snapshot: 0,
            stop: None,
            reason: None,
            request_id: None,
            idempotency: None,
            attempt: 0,
        }
    }
}

/// One published state of a solve: what images and reports of that moment are made from. Immutable
/// once published; shared by `Arc`, so readers never hold anything the solver needs.
#[derive(Clone)]
pub struct Snapshot {
    /// The model the values belong to (adaptive meshing moves to refined ones as it goes).
    pub model: Arc<Model>,
    pub values: SnapshotValues,
}

/// A snapshot's numbers, without the model: what persistence keeps of a finished job.
#[derive(Clone, Debug)]
pub struct SnapshotValues {
    /// 1 for the first snapshot of a job, then one more per snapshot.
    pub version: u64,
    /// Per element: radiosity plus the ambient term, W/m² (what images show).
    pub display: Vec<Radiosity>,
    /// Per element: the solved radiosity alone, W/m² (what reports show).
    pub radiosity: Vec<Radiosity>,
    pub progress: Progress,
    pub energy: Energy,
    /// Irradiance of the ambient term, W/m².
    pub ambient: Irradiance,
    pub max_row_sum: f64,
    /// Set on the last snapshot of a solve.
    pub stop: Option<StopReason>,
}

impl SnapshotValues {
    /// The values as a snapshot of `model`, which must have one element per value (a kept
    /// snapshot joined with its model rebuilt after a restart).
    pub fn of(self, model: Arc<Model>) -> Result<Snapshot, String> {
        let elements = model.mesh.elements.len();
        if self.display.len() != elements || self.radiosity.len() != elements {
            return Err(format!(
                "the kept snapshot holds {} element values, and the rebuilt scene has {elements} elements",
                self.display.len()
            ));
        }
        Ok(Snapshot { model, values: self })
    }
}

impl std::ops::Deref for Snapshot {
    type Target = SnapshotValues;
    fn deref(&self) -> &SnapshotValues {
        &self.values
    }
}

impl std::fmt::Debug for Snapshot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Snapshot")
            .field("elements", &self.model.mesh.elements.len())
            .field("values", &self.values)
            .finish()
    }
}

/// How a submission's body was sent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SourceKind {
    /// `model/gltf-binary`.
    Glb,
    /// `model/gltf+json` with `data:` URIs.
    Gltf,
    /// `multipart/form-data`: the scene and the files it refers to.
    Multipart,
}

/// A submission as it arrived: what a durable store keeps, so that a restarted server can rebuild
/// the job's model from it (import and meshing are deterministic).
#[derive(Clone, Debug)]
pub struct Source {
    pub kind: SourceKind,
    /// The scene's name in messages.
    pub file: String,
    pub scene: Bytes,
    /// The files a multipart scene refers to, by the name its URIs use.
    pub parts: Vec<(String, Bytes)>,
}

impl Source {
    /// Bytes held.
    pub fn len(&self) -> usize {
        self.scene.len() + self.parts.iter().map(|(n, b)| n.len() + b.len()).sum::<usize>()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What a finished job leaves: its final snapshot and the default view of it in every format, as
/// served.
#[derive(Clone, Debug)]
pub struct Results {
    pub snapshot: Arc<Snapshot>,
    pub files: Vec<(Format, Bytes)>,
}
