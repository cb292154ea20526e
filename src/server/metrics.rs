//! Prometheus metrics, served as OpenMetrics text at `GET /metrics`.
//!
//! prometheus-client keeps a registry per server (no global recorder), so several servers in one
//! process — as in the tests — keep their numbers apart. Counters get the `_total` suffix from the
//! encoder.

use super::job::JobState;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;

/// The media type of the exposition.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StateLabel {
    pub state: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RouteLabels {
    pub method: String,
    /// The route pattern (`/v1/jobs/{id}`), never the raw path, which holds job ids.
    pub route: String,
    pub status: String,
}

pub struct Metrics {
    registry: Registry,
    /// Jobs stored, by state; set from the store at every scrape.
    pub jobs: Family<StateLabel, Gauge>,
    pub submitted: Counter,
    /// Jobs that reached a terminal state, by state.
    pub finished: Family<StateLabel, Counter>,
    /// Hemicube shots of all jobs.
    pub shots: Counter,
    /// Wall-clock seconds per solve.
    pub solve_seconds: Histogram,
    pub rejected_full: Counter,
    /// Jobs a durable store found unfinished at startup and queued again.
    pub requeued: Counter,
    /// Store operations that failed.
    pub storage_errors: Counter,
    /// Models rebuilt from a kept submission (after a restart).
    pub rebuilt: Counter,
    pub sse_clients: Gauge,
    pub http_requests: Family<RouteLabels, Counter>,
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

impl Metrics {
    pub fn new() -> Self {
        let mut registry = Registry::default();
        let jobs = Family::<StateLabel, Gauge>::default();
        registry.register("hemirad_jobs", "Jobs stored, by state", jobs.clone());
        let submitted = Counter::default();
        registry.register("hemirad_jobs_submitted", "Jobs accepted into the queue", submitted.clone());
        let finished = Family::<StateLabel, Counter>::default();
        registry.register("hemirad_jobs_finished", "Jobs that reached a terminal state", finished.clone());
        let shots = Counter::default();
        registry.register("hemirad_solver_shots", "Hemicube shots, all jobs", shots.clone());
        // 10 ms to about 1.4 h in factors of 2.5.
        let solve_seconds = Histogram::new(exponential_buckets(0.01, 2.5, 14));
        registry.register("hemirad_solve_seconds", "Wall-clock time per solve, seconds", solve_seconds.clone());
        let rejected_full = Counter::default();
        registry.register(
            "hemirad_jobs_rejected_full",
            "Submissions refused because the queue or store was full",
            rejected_full.clone(),
        );
        let requeued = Counter::default();
        registry.register("hemirad_jobs_requeued", "Unfinished jobs queued again after a restart", requeued.clone());
        let storage_errors = Counter::default();
        registry.register("hemirad_storage_errors", "Store operations that failed", storage_errors.clone());
        let rebuilt = Counter::default();
        registry.register("hemirad_models_rebuilt", "Scenes meshed again from a kept submission", rebuilt.clone());
        let sse_clients = Gauge::default();
        registry.register("hemirad_sse_clients", "Open event streams", sse_clients.clone());
        let http_requests = Family::<RouteLabels, Counter>::default();
        registry.register("hemirad_http_requests", "HTTP requests by route and status", http_requests.clone());
        for st in JobState::ALL {
            jobs.get_or_create(&StateLabel { state: st.as_str().into() }).set(0);
        }
        Metrics {
            registry,
            jobs,
            submitted,
            finished,
            shots,
            solve_seconds,
            rejected_full,
            requeued,
            storage_errors,
            rebuilt,
            sse_clients,
            http_requests,
        }
    }

    /// Sets the per-state gauges from `counts` (in [`JobState::ALL`] order) and encodes everything.
    pub fn render(&self, counts: [usize; 6]) -> String {
        for (st, n) in JobState::ALL.into_iter().zip(counts) {
            self.jobs.get_or_create(&StateLabel { state: st.as_str().into() }).set(n as i64);
        }
        let mut out = String::new();
        if prometheus_client::encoding::text::encode(&mut out, &self.registry).is_err() {
            out.clear();
        }
        out
    }
}
