//! `hemirad serve`: the HTTP render service; `hemirad healthcheck`: the container's probe of it.
//!
//! Every flag has a matching `HEMIRAD_*` environment variable, which is how a container is
//! configured. Durations take a number of seconds (`90`, `1.5`) or units (`250ms`, `15m`, `1.5h`,
//! `1h 30m`, `2d`); sizes take bytes (`65536`) or binary units (`64M` and `64MiB` are 64 × 2²⁰, as
//! are `K`, `G`).

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use hemirad::server::config::{self, parse_duration, parse_size, Config};
use hemirad::server::Server;
use std::io::{Read, Write};
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, TcpStream};
use std::path::PathBuf;
use std::time::Duration;

#[derive(Clone, Copy, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object per line.
    Json,
}

#[derive(Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "HEMIRAD_LISTEN", default_value = config::DEFAULT_LISTEN)]
    listen: SocketAddr,
    /// Jobs solving at once (default: the number of cores).
    #[arg(long, env = "HEMIRAD_WORKERS")]
    workers: Option<usize>,
    /// Threads rendering images on request (default: half the cores, at least 1).
    #[arg(long, env = "HEMIRAD_RENDER_THREADS")]
    render_threads: Option<usize>,
    /// Jobs that may wait for a worker; beyond that, submissions get 503 with Retry-After.
    #[arg(long, env = "HEMIRAD_QUEUE", default_value_t = config::DEFAULT_QUEUE)]
    queue: usize,
    /// Jobs kept in all; the oldest finished job is evicted to make room.
    #[arg(long, env = "HEMIRAD_MAX_JOBS", default_value_t = config::DEFAULT_MAX_JOBS)]
    max_jobs: usize,
    /// How long a finished job's results stay: seconds (90), or with units (15m, 1.5h, 2d).
    #[arg(long, env = "HEMIRAD_RETENTION", default_value = "1h", value_parser = parse_duration)]
    retention: Duration,
    /// Largest request body (413 beyond it); bytes, or K, M, G (binary: 64M = 64 MiB).
    #[arg(long, env = "HEMIRAD_MAX_BODY", default_value = "64M", value_parser = parse_size)]
    max_body: usize,
    /// Uploads read at once; more get 503 with Retry-After before their body is read.
    #[arg(long, env = "HEMIRAD_MAX_UPLOADS", default_value_t = config::DEFAULT_MAX_UPLOADS)]
    max_uploads: usize,
    /// Bytes that uploads in flight may hold in all (each reserves its Content-Length, or
    /// --max-body if it sends none); beyond, 503 with Retry-After before the body is read.
    #[arg(long, env = "HEMIRAD_UPLOAD_BUDGET", default_value = "256M", value_parser = parse_size)]
    upload_budget: usize,
    /// Keep jobs and results in this folder, so that a restarted server lists them again, serves
    /// the same results and runs again the jobs it was solving (default: in memory only).
    #[arg(long, env = "HEMIRAD_DATA_DIR")]
    data_dir: Option<PathBuf>,
    /// Keep jobs in this PostgreSQL database and share them with every API node and worker using
    /// it (a libpq URL: postgres://user:password@host/db, or postgresql:///db?host=/socket/dir);
    /// takes precedence over --data-dir.
    #[arg(long, env = "HEMIRAD_DATABASE_URL")]
    database: Option<String>,
    /// Only serve the API: solve no jobs here (workers and other nodes on the database do).
    #[arg(long, env = "HEMIRAD_NO_SOLVE")]
    no_solve: bool,
    /// With --database: how long a worker's claim on a job lasts without renewal (renewed every
    /// quarter of it); a worker that dies costs its jobs about this long.
    #[arg(long, env = "HEMIRAD_LEASE", default_value = "10s", value_parser = parse_duration)]
    lease: Duration,
    /// With --database: lost leases (crashed or cut-off workers) after which a job fails.
    #[arg(long, env = "HEMIRAD_MAX_ATTEMPTS", default_value_t = config::DEFAULT_MAX_ATTEMPTS)]
    max_attempts: u32,
    /// With --database: least time between two snapshots of a running job stored for other nodes.
    #[arg(long, env = "HEMIRAD_SNAPSHOT_STORE_INTERVAL", default_value = "2s", value_parser = parse_duration)]
    snapshot_store_interval: Duration,
    /// With --database: keep snapshots and results in this object store instead of the database
    /// (file:///folder/every/node/mounts; s3://, gs://, az:// in builds with the cloud-blobs feature).
    #[arg(long, env = "HEMIRAD_BLOB_STORE")]
    blob_store: Option<String>,
    /// With --database: connections this process keeps to the database.
    #[arg(long, env = "HEMIRAD_DATABASE_CONNECTIONS", default_value_t = config::DEFAULT_DATABASE_CONNECTIONS)]
    database_connections: u32,
    /// Most triangles in an uploaded scene (422 beyond it).
    #[arg(long, env = "HEMIRAD_MAX_TRIANGLES", default_value_t = config::DEFAULT_MAX_TRIANGLES)]
    max_triangles: u64,
    /// Most node instances in an uploaded scene's graph (422 beyond it).
    #[arg(long, env = "HEMIRAD_MAX_NODES", default_value_t = config::DEFAULT_MAX_NODES)]
    max_nodes: usize,
    /// Deepest node nesting in an uploaded scene (422 beyond it).
    #[arg(long, env = "HEMIRAD_MAX_DEPTH", default_value_t = config::DEFAULT_MAX_DEPTH)]
    max_depth: usize,
    /// Most JSON objects in an uploaded glTF, counted before parsing (422 beyond it).
    #[arg(long, env = "HEMIRAD_MAX_GLTF_OBJECTS", default_value_t = config::DEFAULT_MAX_GLTF_OBJECTS)]
    max_gltf_objects: usize,
    /// Most pixels in one texture, checked from its header before decoding (larger ones are
    /// dropped with a warning; the material's factor applies).
    #[arg(long, env = "HEMIRAD_MAX_TEXTURE_PIXELS", default_value_t = config::DEFAULT_MAX_TEXTURE_PIXELS)]
    max_texture_pixels: u64,
    /// Most camera instances in an uploaded scene (422 beyond it).
    #[arg(long, env = "HEMIRAD_MAX_CAMERAS", default_value_t = config::DEFAULT_MAX_CAMERAS)]
    max_cameras: usize,
    /// Largest element budget a job may ask for.
    #[arg(long, env = "HEMIRAD_MAX_ELEMENTS", default_value_t = config::DEFAULT_MAX_ELEMENTS)]
    max_elements: usize,
    /// Largest image side in pixels, for jobs and re-renders.
    #[arg(long, env = "HEMIRAD_MAX_IMAGE", default_value_t = config::DEFAULT_MAX_IMAGE_SIDE)]
    max_image: usize,
    /// Largest hemicube resolution.
    #[arg(long, env = "HEMIRAD_MAX_HEMICUBE", default_value_t = config::DEFAULT_MAX_HEMICUBE)]
    max_hemicube: usize,
    /// Largest supersampling factor.
    #[arg(long, env = "HEMIRAD_MAX_SUPERSAMPLE", default_value_t = config::DEFAULT_MAX_SUPERSAMPLE)]
    max_supersample: usize,
    /// Wall-clock limit of one solve (and the time limit of jobs that set none).
    #[arg(long, env = "HEMIRAD_MAX_SOLVE_TIME", default_value = "10m", value_parser = parse_duration)]
    max_solve_time: Duration,
    /// How often a running job publishes a snapshot.
    #[arg(long, env = "HEMIRAD_SNAPSHOT_INTERVAL", default_value = "250ms", value_parser = parse_duration)]
    snapshot_interval: Duration,
    /// Time to answer a request (to its response headers; event streams are unaffected).
    #[arg(long, env = "HEMIRAD_REQUEST_TIMEOUT", default_value = "60s", value_parser = parse_duration)]
    request_timeout: Duration,
    /// Budget for a graceful shutdown on SIGTERM or Ctrl-C.
    #[arg(long, env = "HEMIRAD_SHUTDOWN_TIMEOUT", default_value = "8s", value_parser = parse_duration)]
    shutdown_timeout: Duration,
    /// Memory for encoded images kept for repeated downloads.
    #[arg(long, env = "HEMIRAD_IMAGE_CACHE", default_value = "64M", value_parser = parse_size)]
    image_cache: usize,
    /// Log format (the level comes from RUST_LOG, default `info`).
    #[arg(long, env = "HEMIRAD_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
}

impl ServeArgs {
    fn config(&self) -> Config {
        let d = Config::default();
        let mut c = Config {
            listen: self.listen,
            workers: self.workers.unwrap_or(d.workers),
            render_threads: self.render_threads.unwrap_or(d.render_threads),
            queue: self.queue,
            max_jobs: self.max_jobs,
            retention: self.retention,
            max_body_bytes: self.max_body,
            max_uploads: self.max_uploads,
            upload_budget_bytes: self.upload_budget,
            max_solve_time: self.max_solve_time,
            snapshot_interval: self.snapshot_interval,
            request_timeout: self.request_timeout,
            shutdown_timeout: self.shutdown_timeout,
            image_cache_bytes: self.image_cache,
            data_dir: self.data_dir.clone(),
            database: self.database.clone(),
            solve: !self.no_solve,
            lease: self.lease,
            max_attempts: self.max_attempts,
            snapshot_store_interval: self.snapshot_store_interval,
            database_connections: self.database_connections,
            blob_store: self.blob_store.clone(),
            max_gltf_objects: self.max_gltf_objects,
            ..d
        };
        c.import.max_file_bytes = self.max_body as u64;
        c.import.max_triangles = self.max_triangles;
        c.import.max_nodes = self.max_nodes;
        c.import.max_depth = self.max_depth;
        c.import.max_cameras = self.max_cameras;
        c.import.max_texture_pixels = self.max_texture_pixels;
        c.caps.max_width = self.max_image;
        c.caps.max_height = self.max_image;
        c.caps.max_elements = self.max_elements;
        c.caps.max_hemicube = self.max_hemicube;
        c.caps.max_supersample = self.max_supersample;
        c
    }
}

fn init_logging(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    // A second initialisation (impossible in the binary) would only keep the first subscriber.
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().flatten_event(true).with_current_span(true).try_init(),
    };
}

/// Completes on Ctrl-C or SIGTERM (what `docker stop` and Kubernetes send).
async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}

/// Where jobs are kept, for the startup line (a database URL without its password).
fn storage(config: &Config) -> String {
    if let Some(url) = &config.database {
        let shown = url.split_once('@').map_or(url.as_str(), |(_, host)| host);
        return format!("database {shown}");
    }
    config.data_dir.as_ref().map_or("(none: jobs in memory)".to_owned(), |d| d.display().to_string())
}

pub fn run(args: ServeArgs) -> Result<()> {
    run_as(args, false)
}

/// `hemirad worker`: the same flags; claims and solves jobs from `--database`, serves no API.
pub fn worker(args: ServeArgs) -> Result<()> {
    run_as(args, true)
}

fn run_as(args: ServeArgs, worker: bool) -> Result<()> {
    init_logging(args.log_format);
    let config = args.config();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("hemirad-http")
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async {
        let server =
            if worker { Server::bind_worker(config.clone()).await? } else { Server::bind(config.clone()).await? };
        let addr = server.local_addr()?;
        let (workers, store) = (config.workers, storage(&config));
        if worker {
            tracing::info!(%addr, workers, store, "hemirad worker ready; health at http://{addr}/healthz");
        } else {
            let (queue, max_body, solve) = (config.queue, config.max_body_bytes, config.solve);
            tracing::info!(
                %addr, workers, queue, max_body, solve, store,
                "hemirad serving; submit with POST http://{addr}/v1/jobs"
            );
        }
        server.run(shutdown_signal()).await?;
        anyhow::Ok(())
    })?;
    // Threads still inside a blocking call (a render, say) are not waited for.
    runtime.shutdown_timeout(Duration::from_secs(1));
    Ok(())
}

#[derive(Args)]
pub struct HealthcheckArgs {
    /// The address the server listens on (an unspecified address means this machine).
    #[arg(long, env = "HEMIRAD_LISTEN", default_value = config::DEFAULT_LISTEN)]
    listen: SocketAddr,
    /// Give up after this long.
    #[arg(long, default_value = "2s", value_parser = parse_duration)]
    timeout: Duration,
}

/// GETs `/healthz` with a plain socket (the runtime image has no curl) and fails unless it is 200.
pub fn healthcheck(args: HealthcheckArgs) -> Result<()> {
    let mut addr = args.listen;
    if addr.ip().is_unspecified() {
        addr.set_ip(match addr.ip() {
            IpAddr::V4(_) => IpAddr::V4(Ipv4Addr::LOCALHOST),
            IpAddr::V6(_) => IpAddr::V6(Ipv6Addr::LOCALHOST),
        });
    }
    let mut s = TcpStream::connect_timeout(&addr, args.timeout).with_context(|| format!("cannot connect to {addr}"))?;
    s.set_read_timeout(Some(args.timeout))?;
    s.set_write_timeout(Some(args.timeout))?;
    write!(s, "GET /healthz HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n")?;
    let mut head = [0u8; 64];
    let n = s.read(&mut head).context("no answer")?;
    let line = String::from_utf8_lossy(&head[..n]);
    let status = line.split_whitespace().nth(1).unwrap_or("");
    if status != "200" {
        bail!("GET http://{addr}/healthz answered {:?}", line.lines().next().unwrap_or(""));
    }
    Ok(())
}
