//! The HTTP render service behind `hemirad serve`: clients submit glTF scenes as jobs, watch them
//! converge through progressively better snapshots, and download them in every output format
//! (PNG, EXR, the JSON report).
//!
//! The modules, in the order a request meets them:
//!
//! * [`routes`] — the router ([`app`]), middleware and handlers; [`error`] — the one error type and
//!   its `application/problem+json` form; [`wire`] — the JSON shapes of `api/openapi.yaml`.
//! * [`upload`] — media types, the body limit, multipart parts, and import plus meshing.
//! * [`manager`] — admission, the bounded FIFO queue, the solver pool, cancellation, expiry;
//!   [`solve`] — the job body that runs on the pool and publishes snapshots.
//! * [`live`] — what the server holds for its jobs in memory: models, latest snapshots, status
//!   channels and cancellation tokens.
//! * [`store`] — the [`Persistence`](store::Persistence) interface and the in-memory
//!   implementation, which keeps records only; [`disk`] — the one behind `--data-dir` (atomic,
//!   sealed files, recovery and migration at startup); [`job`] — ids, states, transitions,
//!   records, snapshots, submissions and results.
//! * [`queue`] — a queue shared by several processes ([`JobQueue`](queue::JobQueue): claims,
//!   leases, cancel requests, events) and the feed that follows jobs other processes run; [`pg`]
//!   — the store and queue on PostgreSQL behind `--database`; [`worker`] — `hemirad worker`, a
//!   process that only solves.
//! * [`images`] — every output format of a snapshot, made on request and cached; [`events`] — SSE.
//! * [`metrics`] — Prometheus counters; [`config`] — every limit, with its default.
//! * [`web`] — the web page at `/` and the files it loads, compiled in.
//!
//! Threads: the async runtime only parses, routes and streams. Solves run on a rayon pool of
//! `workers` threads, renders on a separate rayon pool entered from `spawn_blocking`, imports on
//! tokio's blocking threads (bounded by a semaphore).

pub mod config;
pub mod disk;
pub mod error;
pub mod events;
pub mod images;
pub mod job;
pub mod live;
pub mod manager;
pub mod metrics;
pub mod pg;
pub mod queue;
pub mod remote;
pub mod routes;
pub mod solve;
pub mod store;
pub mod upload;
pub mod web;
pub mod wire;
pub mod worker;

pub use config::Config;
pub use routes::app;

use job::JobRecord;
use live::LiveCache;
use queue::JobQueue;
use std::future::{Future, IntoFuture};
use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};
use std::time::Instant;
use store::{MemoryStore, Persistence};
use thiserror::Error;
use tokio::sync::Semaphore;
use tokio_util::sync::CancellationToken;

/// What the handlers share.
pub struct AppState {
    pub config: Arc<Config>,
    pub store: Arc<dyn Persistence>,
    pub live: Arc<LiveCache>,
    pub manager: Arc<manager::Manager>,
    pub renderer: Arc<images::Renderer>,
    pub metrics: Arc<metrics::Metrics>,
    /// Cancelled when shutdown begins: ends event streams and, through child tokens, every job.
    pub shutdown: CancellationToken,
    /// Bounds concurrent imports (parse and mesh) on the blocking threads.
    pub imports: Arc<Semaphore>,
    /// Bounds the uploads read at once, by count and by bytes.
    pub uploads: upload::UploadBudget,
}

pub type Shared = Arc<AppState>;

#[derive(Debug, Error)]
pub enum ServerError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("data directory: {0}")]
    DataDir(String),
    #[error("database: {0}")]
    Database(String),
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// The stores a server runs on.
pub struct Stores {
    pub store: Arc<dyn Persistence>,
    /// The queue shared with other processes, when the store is a shared database.
    pub queue: Option<Arc<dyn JobQueue>>,
    /// Jobs to run again in this process (those a previous one left unfinished).
    pub requeue: Vec<Arc<JobRecord>>,
}

impl AppState {
    /// State with an in-memory store (`config.data_dir` is not looked at).
    pub fn new(config: Config) -> Result<Shared, ServerError> {
        let store = Arc::new(MemoryStore::new(config.max_jobs));
        AppState::with_store(config, store, Vec::new())
    }

    /// State over any store; `requeue` are the store's queued jobs to run (call inside a tokio
    /// runtime if there are any).
    pub fn with_store(
        config: Config,
        store: Arc<dyn Persistence>,
        requeue: Vec<Arc<JobRecord>>,
    ) -> Result<Shared, ServerError> {
        AppState::with_stores(config, Stores { store, queue: None, requeue })
    }

    /// State over the stores [`open_store`] opened.
    pub fn with_stores(config: Config, stores: Stores) -> Result<Shared, ServerError> {
        let Stores { store, queue, requeue } = stores;
        config.validate().map_err(ServerError::Config)?;
        let config = Arc::new(config);
        let metrics = Arc::new(metrics::Metrics::new());
        let shutdown = CancellationToken::new();
        let renderer = Arc::new(images::Renderer::new(&config).map_err(ServerError::Config)?);
        let live = Arc::new(LiveCache::new());
        let imports = Arc::new(Semaphore::new(config.workers.max(2)));
        let manager = manager::Manager::new(manager::Parts {
            config: config.clone(),
            store: store.clone(),
            live: live.clone(),
            metrics: metrics.clone(),
            renderer: renderer.clone(),
            imports: imports.clone(),
            shutdown: shutdown.clone(),
            queue,
        })
        .map_err(ServerError::Config)?;
        manager.requeue(requeue);
        Ok(Arc::new(AppState {
            uploads: upload::UploadBudget::new(&config),
            imports,
            config,
            store,
            live,
            manager,
            renderer,
            metrics,
            shutdown,
        }))
    }
}

/// Opens the store `config` asks for: the shared database (migrated to this version's schema),
/// in memory, or the data directory (migrated and recovered off the async threads). Returns it
/// with the jobs it holds as queued, to run again here (none with a shared database: they are
/// claimed from it).
pub async fn open_store(config: &Config) -> Result<Stores, ServerError> {
    if let Some(url) = &config.database {
        let opts = pg::PgOptions {
            max_jobs: config.max_jobs,
            queue: config.queue,
            node: pg::node_name(),
            connections: config.database_connections,
            connect_wait: DATABASE_WAIT,
            blob_store: config.blob_store.clone(),
        };
        let t = Instant::now();
        let store = Arc::new(pg::PgStore::connect(url, opts).await.map_err(|e| ServerError::Database(e.0))?);
        tracing::info!(node = store.node(), ms = t.elapsed().as_millis() as u64, "database ready");
        return Ok(Stores { store: store.clone(), queue: Some(store), requeue: Vec::new() });
    }
    let Some(dir) = config.data_dir.clone() else {
        return Ok(Stores { store: Arc::new(MemoryStore::new(config.max_jobs)), queue: None, requeue: Vec::new() });
    };
    let (capacity, faults) = (config.max_jobs, config.faults.clone());
    let t = Instant::now();
    let shown = dir.display().to_string();
    let (store, recovery) = tokio::task::spawn_blocking(move || disk::FileStore::open(&dir, capacity, faults))
        .await
        .map_err(|e| ServerError::DataDir(format!("opening it failed: {e}")))?
        .map_err(|e| ServerError::DataDir(e.0))?;
    tracing::info!(
        dir = %shown,
        jobs = recovery.jobs,
        requeued = recovery.requeue.len(),
        migrated = recovery.migrated,
        quarantined = recovery.quarantined.len(),
        quarantine_pruned = recovery.quarantine_pruned,
        partial_files = recovery.partial_files,
        deleted = recovery.deleted,
        trash = recovery.trash,
        ms = t.elapsed().as_millis() as u64,
        "data directory opened"
    );
    let store: Arc<dyn Persistence> = Arc::new(store);
    let queued = store.queued().await.map_err(|e| ServerError::DataDir(e.0))?;
    Ok(Stores { store, queue: None, requeue: queued })
}

/// How long startup waits for the shared database to answer (a container started with it).
const DATABASE_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// A bound listener and the service's state, ready to run.
pub struct Server {
    listener: tokio::net::TcpListener,
    state: Shared,
    /// What the listener serves: the API, or a worker's health and metrics.
    app: fn(Shared) -> axum::Router,
}

impl Server {
    /// Validates `config`, opens its store (recovering a data directory), starts the thread pools
    /// and binds the listening socket.
    pub async fn bind(config: Config) -> Result<Server, ServerError> {
        config.validate().map_err(ServerError::Config)?;
        let addr = config.listen;
        let stores = open_store(&config).await?;
        let state = AppState::with_stores(config, stores)?;
        let listener =
            tokio::net::TcpListener::bind(addr).await.map_err(|source| ServerError::Bind { addr, source })?;
        Ok(Server { listener, state, app })
    }

    /// Like [`bind`](Self::bind), for `hemirad worker`: a process that claims jobs from the shared
    /// database (`config.database`, required) and solves them, and listens only for its health
    /// and metrics.
    pub async fn bind_worker(mut config: Config) -> Result<Server, ServerError> {
        if config.database.is_none() {
            return Err(ServerError::Config("a worker needs a database to claim jobs from".into()));
        }
        config.solve = true;
        let mut server = Server::bind(config).await?;
        server.app = worker::app;
        Ok(server)
    }

    pub fn local_addr(&self) -> Result<SocketAddr, ServerError> {
        Ok(self.listener.local_addr()?)
    }

    pub fn state(&self) -> Shared {
        self.state.clone()
    }

    /// Serves until `signal` completes, then shuts down gracefully: new jobs are refused, queued
    /// and running jobs are cancelled (a solve notices within milliseconds), event streams end,
    /// in-flight requests finish. Connections still open after `shutdown_timeout` are dropped, so
    /// this returns within that budget plus a moment.
    pub async fn run(self, signal: impl Future<Output = ()> + Send + 'static) -> Result<(), ServerError> {
        let state = self.state;
        let manager = state.manager.clone();
        let shutdown = state.shutdown.clone();
        let budget = state.config.shutdown_timeout;
        let began: Arc<OnceLock<Instant>> = Arc::new(OnceLock::new());
        manager.clone().start_background(state.config.solve);
        {
            let (manager, shutdown, began) = (manager.clone(), shutdown.clone(), began.clone());
            tokio::spawn(async move {
                tokio::select! {
                    _ = signal => {}
                    // Shutdown begun some other way (a test cancelling the token directly).
                    _ = shutdown.cancelled() => {}
                }
                let _ = began.set(Instant::now());
                tracing::info!("shutting down: refusing new jobs, cancelling running ones");
                manager.begin_shutdown();
            });
        }
        let stop_accepting = {
            let shutdown = shutdown.clone();
            async move { shutdown.cancelled().await }
        };
        let serve = axum::serve(self.listener, (self.app)(state.clone())).with_graceful_shutdown(stop_accepting);
        let mut serve = std::pin::pin!(serve.into_future());
        let hard_stop = async {
            shutdown.cancelled().await;
            tokio::time::sleep(budget).await;
        };
        tokio::select! {
            r = &mut serve => r?,
            _ = hard_stop => tracing::warn!(?budget, "connections still open after the shutdown budget; dropping them"),
        }
        let spent = began.get().map_or(budget, |t| t.elapsed());
        if tokio::time::timeout(budget.saturating_sub(spent), manager.wait_idle()).await.is_err() {
            tracing::warn!("jobs still finishing after the shutdown budget");
        }
        tracing::info!("stopped");
        Ok(())
    }
}
