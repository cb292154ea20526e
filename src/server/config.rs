//! Server configuration: every limit the service enforces, with its default and the reason for it.
//!
//! The `hemirad serve` flags (and their `HEMIRAD_*` environment variables) fill a [`Config`]; tests
//! build one directly. Nothing here reads the environment itself.

use crate::scene::ImportLimits;
use crate::settings::Caps;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::Notify;

/// Where the service listens by default outside a container (the image sets `0.0.0.0:8080`).
pub const DEFAULT_LISTEN: &str = "127.0.0.1:8080";
/// Jobs that may wait for a worker. A queued job holds its meshed scene, so the queue bounds memory
/// as much as latency.
pub const DEFAULT_QUEUE: usize = 16;
/// Jobs kept (queued, running and finished). Finished jobs beyond this are evicted oldest first.
pub const DEFAULT_MAX_JOBS: usize = 100;
/// How long a finished job's results stay, seconds.
pub const DEFAULT_RETENTION_SECS: u64 = 3600;
/// Uploads read at once: each holds its bytes in memory until its job is queued.
pub const DEFAULT_MAX_UPLOADS: usize = 8;
/// Bytes that uploads in flight may hold in all: four bodies of the default limit.
pub const DEFAULT_UPLOAD_BUDGET_BYTES: usize = 4 * DEFAULT_MAX_BODY_BYTES;
/// Largest request body, bytes: a 64 MiB `.glb` holds a few million triangles, far more than the
/// default element budget can resolve.
pub const DEFAULT_MAX_BODY_BYTES: usize = 64 << 20;
/// Triangles in an uploaded scene as instanced by its nodes.
pub const DEFAULT_MAX_TRIANGLES: u64 = 2_000_000;
/// Node instances visited in an uploaded scene's graph: a file that instances a subtree many times
/// can describe far more nodes than it contains.
pub const DEFAULT_MAX_NODES: usize = 100_000;
/// Deepest node nesting accepted; real scenes nest a few dozen levels at most.
pub const DEFAULT_MAX_DEPTH: usize = 256;
/// Pixels of one texture (checked from its header before decoding): 16 Mpx, 64 MiB as RGBA8.
pub const DEFAULT_MAX_TEXTURE_PIXELS: u64 = 16 << 20;
/// Camera instances in an uploaded scene; a job renders one of them.
pub const DEFAULT_MAX_CAMERAS: usize = 1024;
/// Objects in an uploaded glTF's JSON. The glTF reader holds each as a struct (measured: about
/// 320 bytes per empty node), so this bounds its memory at about 32 MB per import whatever the
/// body size; Sponza, a large scene, has 1235.
pub const DEFAULT_MAX_GLTF_OBJECTS: usize = 100_000;
/// Element budget a job may ask for. Memory is O(elements) (one form-factor row at a time):
/// `hemirad render --elements 200000 --hemicube 32 --max-shots 5` peaks at 88 MB resident, about
/// 0.4 KiB per element, and a stored job adds two snapshot arrays of 24 bytes per element.
pub const DEFAULT_MAX_ELEMENTS: usize = 200_000;
/// Largest image side, pixels, for jobs and re-renders.
pub const DEFAULT_MAX_IMAGE_SIDE: usize = 4096;
/// Largest hemicube resolution. Shot cost grows with R², and 1024 is already 8× the default.
pub const DEFAULT_MAX_HEMICUBE: usize = 1024;
/// Largest supersampling factor: render cost grows with its square.
pub const DEFAULT_MAX_SUPERSAMPLE: usize = 8;
/// Wall-clock budget of one solve, seconds; jobs without a `time_limit` get this one.
pub const DEFAULT_MAX_SOLVE_SECS: u64 = 600;
/// How often a running solve publishes a snapshot (image state and progress), milliseconds.
pub const DEFAULT_SNAPSHOT_MS: u64 = 250;
/// Time to response headers, seconds. Uploads of [`DEFAULT_MAX_BODY_BYTES`] need a few seconds on
/// a slow link; event streams are not affected (their headers go out at once).
pub const DEFAULT_REQUEST_TIMEOUT_SECS: u64 = 60;
/// Budget for a graceful shutdown, seconds: under `docker stop`'s 10 s before SIGKILL.
pub const DEFAULT_SHUTDOWN_TIMEOUT_SECS: u64 = 8;
/// Encoded images kept for repeated downloads, bytes in all.
pub const DEFAULT_IMAGE_CACHE_BYTES: usize = 64 << 20;
/// `Retry-After` advised when the queue is full, seconds.
pub const DEFAULT_RETRY_AFTER_SECS: u64 = 5;
/// A worker's lease on a job it claimed from a shared database, seconds: renewed every quarter of
/// it, so a worker that dies costs its job about this long before another worker takes it over.
pub const DEFAULT_LEASE_SECS: u64 = 10;
/// Times a job's lease may run out (its worker died or lost the database) before the job fails:
/// a scene that crashes every worker that solves it must not take the farm down one by one.
pub const DEFAULT_MAX_ATTEMPTS: u32 = 3;
/// Least time between two snapshots a worker keeps in the shared database for one job, seconds:
/// each is the job's per-element values and its default image.
pub const DEFAULT_SNAPSHOT_STORE_SECS: u64 = 2;
/// Connections each process keeps to the shared database.
pub const DEFAULT_DATABASE_CONNECTIONS: u32 = 8;

/// Everything the service needs to know to run.
#[derive(Clone, Debug)]
pub struct Config {
    pub listen: SocketAddr,
    /// Jobs solving at once; also the solver thread pool's size.
    pub workers: usize,
    /// Threads that render images on request (a pool apart from the solver's).
    pub render_threads: usize,
    /// Jobs that may wait for a worker.
    pub queue: usize,
    /// Jobs stored in all.
    pub max_jobs: usize,
    /// How long a finished job's results stay.
    pub retention: Duration,
    /// Largest request body, bytes.
    pub max_body_bytes: usize,
    /// Uploads read at once; more are refused (503) before their body is read.
    pub max_uploads: usize,
    /// Bytes uploads in flight may hold (each reserves its `Content-Length`, or `max_body_bytes`
    /// if it declares none); beyond, 503 before the body is read.
    pub upload_budget_bytes: usize,
    /// Caps on uploaded scenes (file bytes follow `max_body_bytes`).
    pub import: ImportLimits,
    /// Most objects in an uploaded glTF's JSON, counted before it is parsed.
    pub max_gltf_objects: usize,
    /// Caps on job settings and image sizes.
    pub caps: Caps,
    /// Wall-clock budget of one solve.
    pub max_solve_time: Duration,
    /// Interval between snapshots of a running solve.
    pub snapshot_interval: Duration,
    pub request_timeout: Duration,
    pub shutdown_timeout: Duration,
    /// Encoded images kept, bytes.
    pub image_cache_bytes: usize,
    /// Advised wait after a 503 for a full queue.
    pub retry_after: Duration,
    /// Where jobs and results are kept across restarts; `None`: in memory only.
    pub data_dir: Option<PathBuf>,
    /// A PostgreSQL URL: jobs are kept in the database and claimed from it by every process that
    /// solves (API nodes and workers sharing it). Takes precedence over `data_dir`.
    pub database: Option<String>,
    /// Whether this process solves jobs (an API node started with `--no-solve` does not).
    pub solve: bool,
    /// A claimed job's lease (renewed every quarter of it).
    pub lease: Duration,
    /// Lost leases after which a job fails.
    pub max_attempts: u32,
    /// Least time between two snapshots of one job kept in the shared database.
    pub snapshot_store_interval: Duration,
    /// Connections to the shared database.
    pub database_connections: u32,
    /// With `database`: an object store URL (`file:///shared/folder`, `s3://bucket/prefix`…) for
    /// snapshots and results instead of the database's `bytea` columns.
    pub blob_store: Option<String>,
    /// Faults injected by tests.
    pub faults: Faults,
}

/// Faults a test can inject to see the service survive them. No flag or environment variable sets
/// these: they exist for the test suite alone, and every one is off by default.
#[derive(Clone, Debug, Default)]
pub struct Faults {
    /// While set, every write to the data directory fails as a full disk would (`ENOSPC`).
    pub disk_full: Arc<AtomicBool>,
    /// When set, the next solve to start panics after its first shot (and clears the flag).
    pub panic_next_solve: Arc<AtomicBool>,
    /// While set, deleting a job's files stops after the first one, as a crash part way would.
    pub crash_mid_delete: Arc<AtomicBool>,
    /// When set, the next rebuild of a job's model (and clears the flag) waits for
    /// `release_rebuild` before it starts.
    pub stall_next_rebuild: Arc<AtomicBool>,
    pub release_rebuild: Arc<Notify>,
    /// When set, the next storage task of the data directory panics (and clears the flag).
    pub panic_next_storage_task: Arc<AtomicBool>,
}

/// The importer's caps as the server sets them; caps the server does not set keep the importer's
/// defaults.
fn server_import_limits(max_body_bytes: usize) -> ImportLimits {
    let mut l = ImportLimits { max_file_bytes: max_body_bytes as u64, ..ImportLimits::default() };
    l.max_triangles = DEFAULT_MAX_TRIANGLES;
    l.max_nodes = DEFAULT_MAX_NODES;
    l.max_depth = DEFAULT_MAX_DEPTH;
    l.max_cameras = DEFAULT_MAX_CAMERAS;
    l.max_texture_pixels = DEFAULT_MAX_TEXTURE_PIXELS;
    l
}

/// The machine's core count (1 when it cannot be told).
pub fn cores() -> usize {
    std::thread::available_parallelism().map(usize::from).unwrap_or(1)
}

impl Default for Config {
    fn default() -> Self {
        let cores = cores();
        let max_body_bytes = DEFAULT_MAX_BODY_BYTES;
        Config {
            listen: SocketAddr::from(([127, 0, 0, 1], 8080)),
            workers: cores,
            render_threads: cores.div_ceil(2),
            queue: DEFAULT_QUEUE,
            max_jobs: DEFAULT_MAX_JOBS,
            retention: Duration::from_secs(DEFAULT_RETENTION_SECS),
            max_body_bytes,
            max_uploads: DEFAULT_MAX_UPLOADS,
            upload_budget_bytes: DEFAULT_UPLOAD_BUDGET_BYTES,
            import: server_import_limits(max_body_bytes),
            max_gltf_objects: DEFAULT_MAX_GLTF_OBJECTS,
            caps: Caps {
                max_width: DEFAULT_MAX_IMAGE_SIDE,
                max_height: DEFAULT_MAX_IMAGE_SIDE,
                max_elements: DEFAULT_MAX_ELEMENTS,
                max_hemicube: DEFAULT_MAX_HEMICUBE,
                max_supersample: DEFAULT_MAX_SUPERSAMPLE,
            },
            max_solve_time: Duration::from_secs(DEFAULT_MAX_SOLVE_SECS),
            snapshot_interval: Duration::from_millis(DEFAULT_SNAPSHOT_MS),
            request_timeout: Duration::from_secs(DEFAULT_REQUEST_TIMEOUT_SECS),
            shutdown_timeout: Duration::from_secs(DEFAULT_SHUTDOWN_TIMEOUT_SECS),
            image_cache_bytes: DEFAULT_IMAGE_CACHE_BYTES,
            retry_after: Duration::from_secs(DEFAULT_RETRY_AFTER_SECS),
            data_dir: None,
            database: None,
            solve: true,
            lease: Duration::from_secs(DEFAULT_LEASE_SECS),
            max_attempts: DEFAULT_MAX_ATTEMPTS,
            snapshot_store_interval: Duration::from_secs(DEFAULT_SNAPSHOT_STORE_SECS),
            database_connections: DEFAULT_DATABASE_CONNECTIONS,
            blob_store: None,
            faults: Faults::default(),
        }
    }
}

impl Config {
    /// Checks that the limits make sense together.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("workers", self.workers),
            ("render_threads", self.render_threads),
            ("max_jobs", self.max_jobs),
            ("max_body_bytes", self.max_body_bytes),
            ("max_uploads", self.max_uploads),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(format!("{name} must be at least 1"));
            }
        }
        // Every queued or running job is stored, so the store must hold them all at once.
        if self.max_jobs < self.queue + self.workers {
            return Err(format!(
                "max_jobs ({}) must be at least queue + workers ({} + {})",
                self.max_jobs, self.queue, self.workers
            ));
        }
        // An upload that declares no length reserves a whole body.
        if self.upload_budget_bytes < self.max_body_bytes {
            return Err(format!(
                "the upload budget ({} bytes) must be at least the body limit ({} bytes)",
                self.upload_budget_bytes, self.max_body_bytes
            ));
        }
        if self.snapshot_interval.is_zero() {
            return Err("the snapshot interval must be positive".into());
        }
        if self.max_solve_time.is_zero() {
            return Err("the solve time limit must be positive".into());
        }
        if self.lease < Duration::from_millis(400) {
            return Err("the lease must be at least 400ms (it is renewed every quarter of it)".into());
        }
        if self.blob_store.is_some() && self.database.is_none() {
            return Err("a blob store is used with a database (--database) only".into());
        }
        if self.max_attempts == 0 {
            return Err("max_attempts must be at least 1".into());
        }
        Ok(())
    }
}

/// Parses a duration: a plain number of seconds (`90`, `1.5`), or humantime's notation: numbers
/// with units `ms`, `s`, `m`/`min`, `h`, `d` (`250ms`, `15m`, `1.5h`, `1h 30m`).
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let t = s.trim();
    let parsed = match t.parse::<f64>() {
        Ok(secs) => Duration::try_from_secs_f64(secs).map_err(|e| e.to_string()),
        Err(_) => humantime::parse_duration(t).map_err(|e| e.to_string()),
    };
    parsed.map_err(|e| format!("{s:?} is not a duration (e.g. 90, 250ms, 15m, 24h): {e}"))
}

/// Parses a byte size: a number of bytes, or a number with a unit. `K`, `M`, `G` (and `KB`, `MB`,
/// `GB`) are binary, as `KiB`, `MiB`, `GiB` are: `64M` is 64 × 2²⁰ bytes.
pub fn parse_size(s: &str) -> Result<usize, String> {
    let t = s.trim();
    let unit_at = t.find(|c: char| c.is_ascii_alphabetic()).unwrap_or(t.len());
    let (number, unit) = t.split_at(unit_at);
    // bytesize reads a bare K/M/G as decimal (10³ⁿ); the flags have always meant binary.
    let unit = match unit.to_ascii_lowercase().as_str() {
        u @ ("k" | "kb" | "m" | "mb" | "g" | "gb") => format!("{}iB", u[..1].to_ascii_uppercase()),
        _ => unit.to_owned(),
    };
    let size: bytesize::ByteSize = format!("{number}{unit}")
        .parse()
        .map_err(|e| format!("{s:?} is not a size in bytes (e.g. 65536, 64M): {e}"))?;
    usize::try_from(size.as_u64()).map_err(|_| format!("{s:?} is too large"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_and_sizes_parse() {
        assert_eq!(parse_duration("90").unwrap(), Duration::from_secs(90));
        assert_eq!(parse_duration("250ms").unwrap(), Duration::from_millis(250));
        assert_eq!(parse_duration("15m").unwrap(), Duration::from_secs(900));
        assert_eq!(parse_duration("1.5h").unwrap(), Duration::from_secs(5400));
        assert!(parse_duration("soon").is_err());
        assert!(parse_duration("5 fortnights").is_err());
        assert!(parse_duration("-1").is_err());
        assert_eq!(parse_size("65536").unwrap(), 65536);
        assert_eq!(parse_size("64M").unwrap(), 64 << 20);
        assert_eq!(parse_size("2GiB").unwrap(), 2 << 30);
        assert_eq!(parse_size("1.5K").unwrap(), 1536);
        assert_eq!(parse_duration("1.5").unwrap(), Duration::from_millis(1500));
        assert_eq!(parse_duration("1h 30m").unwrap(), Duration::from_secs(5400));
        assert!(parse_size("lots").is_err());
    }

    #[test]
    fn defaults_are_consistent() {
        Config::default().validate().unwrap();
        let c = Config { max_jobs: 3, queue: 4, ..Config::default() };
        assert!(c.validate().unwrap_err().contains("max_jobs"));
    }
}
