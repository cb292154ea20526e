//! `hemirad worker`: a process that claims jobs from the shared database and solves them. It
//! serves no jobs API (API nodes do, for every job); its listener answers only the container's
//! probes and Prometheus: `/healthz`, `/readyz` (503 while draining or while the database does not
//! answer) and `/metrics`.

use super::routes::{count_requests, healthz, metrics, no_route, readyz};
use super::Shared;
use axum::routing::get;
use axum::{middleware, Router};

/// The worker's router.
pub fn app(state: Shared) -> Router {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .fallback(no_route)
        .layer(middleware::from_fn_with_state(state.clone(), count_requests))
        .with_state(state)
}
