//! The HTTP surface: the router, its middleware and one handler per route.
//!
//! Handlers parse, ask the store or the manager, and answer; CPU work (import, meshing, rendering,
//! reports) goes to blocking threads. [`ROUTES`] lists every route and method, and a test checks it
//! against both this router and `api/openapi.yaml`.

use super::error::{self, ApiError};
use super::events;
use super::images::View;
use super::job::{JobId, JobRecord, JobState};
use super::manager::Submitted;
use super::upload;
use super::wire::{self, DryRunView, Health, ImageQuery, JobList, JobView, ListQuery, Readiness, SettingsInput};
use super::Shared;
use crate::output::Format;
use axum::body::Body;
use axum::extract::{DefaultBodyLimit, FromRequestParts, MatchedPath, Path, Query, Request, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, HeaderName, HeaderValue, Method, StatusCode, Uri};
use axum::middleware::{self, Next};
use axum::response::sse::{KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::de::DeserializeOwned;
use std::sync::Arc;
use std::time::Duration;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::{DefaultOnResponse, TraceLayer};

/// Every route the service answers, as (method, path template). `HEAD` is implied by `GET`.
pub const ROUTES: &[(&str, &str)] = &[
    ("POST", "/v1/jobs"),
    ("GET", "/v1/jobs"),
    ("GET", "/v1/jobs/{id}"),
    ("DELETE", "/v1/jobs/{id}"),
    ("POST", "/v1/jobs/{id}/cancel"),
    ("GET", "/v1/jobs/{id}/image.png"),
    ("GET", "/v1/jobs/{id}/image.exr"),
    ("GET", "/v1/jobs/{id}/report.json"),
    ("GET", "/v1/jobs/{id}/events"),
    ("GET", "/healthz"),
    ("GET", "/readyz"),
    ("GET", "/metrics"),
    ("GET", "/openapi.yaml"),
];

/// The OpenAPI document, served as it is in the repository.
pub const OPENAPI_YAML: &str = include_str!("../../api/openapi.yaml");

/// Polling hint for jobs still queued or running.
const POLL_AFTER: Duration = Duration::from_secs(1);
/// Longest `Idempotency-Key` accepted, characters.
const MAX_IDEMPOTENCY_KEY: usize = 255;
/// Most jobs one `GET /v1/jobs` returns.
const MAX_LIST: usize = 1000;

static REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");
static IDEMPOTENCY_KEY: HeaderName = HeaderName::from_static("idempotency-key");

/// The router with its state and middleware: request ids outermost, then tracing, then the
/// problem+json normaliser, panic catching, the request timeout and the body limit.
pub fn app(state: Shared) -> Router {
    let config = state.config.clone();
    Router::new()
        .route("/v1/jobs", post(submit).get(list_jobs))
        .route("/v1/jobs/{id}", get(get_job).delete(delete_job))
        .route("/v1/jobs/{id}/cancel", post(cancel_job))
        .route("/v1/jobs/{id}/image.png", get(image_png))
        .route("/v1/jobs/{id}/image.exr", get(image_exr))
        .route("/v1/jobs/{id}/report.json", get(report))
        .route("/v1/jobs/{id}/events", get(events))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.yaml", get(openapi))
        .fallback(no_route)
        .layer(middleware::from_fn_with_state(state.clone(), count_requests))
        .layer(DefaultBodyLimit::max(config.max_body_bytes))
        .layer(TimeoutLayer::with_status_code(StatusCode::REQUEST_TIMEOUT, config.request_timeout))
        .layer(CatchPanicLayer::new())
        .layer(middleware::map_response(error::normalize))
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(|req: &Request| {
                    let id = req.headers().get(&REQUEST_ID).and_then(|v| v.to_str().ok()).unwrap_or("");
                    let route = req.extensions().get::<MatchedPath>().map_or("", |m| m.as_str());
                    tracing::info_span!("request", id, method = %req.method(), route)
                })
                .on_response(DefaultOnResponse::new().level(tracing::Level::INFO)),
        )
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        .with_state(state)
}

/// Query parameters whose errors become problem responses.
struct Params<T>(T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequestParts<S> for Params<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, ApiError> {
        Query::<T>::try_from_uri(&parts.uri)
            .map(|q| Params(q.0))
            .map_err(|e| ApiError::Unprocessable(format!("invalid query parameters: {}", e.body_text())))
    }
}

fn job_id(raw: &str) -> Result<JobId, ApiError> {
    JobId::parse(raw).ok_or_else(|| ApiError::NoSuchJob(raw.to_owned()))
}

/// Whether `If-None-Match` names `tag` (weak comparison, RFC 9110 §13.1.2).
fn not_modified(headers: &HeaderMap, tag: &str) -> bool {
    let strip = |t: &str| t.trim().trim_start_matches("W/").to_owned();
    let want = strip(tag);
    headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| v.split(',').map(strip).any(|t| t == "*" || t == want))
}

fn set(res: &mut Response, name: HeaderName, value: &str) {
    if let Ok(v) = HeaderValue::from_str(value) {
        res.headers_mut().insert(name, v);
    }
}

fn not_modified_response(tag: &str) -> Response {
    let mut res = StatusCode::NOT_MODIFIED.into_response();
    set(&mut res, header::ETAG, tag);
    res
}

/// A job as JSON with its validator and, while it is not finished, a polling hint.
fn job_response(status: StatusCode, r: &JobRecord) -> Response {
    let mut res = (status, Json(JobView::of(r))).into_response();
    set(&mut res, header::ETAG, &job_etag(r));
    set(&mut res, header::CACHE_CONTROL, "no-cache");
    if !r.state.is_terminal() {
        res.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from(POLL_AFTER.as_secs()));
    }
    res
}

fn job_etag(r: &JobRecord) -> String {
    format!("\"{}-r{}\"", r.id, r.revision)
}

/// Splits `dry_run` off the submit query; the rest are settings.
fn split_dry_run(query: &str) -> Result<(bool, String), ApiError> {
    let mut dry_run = false;
    let mut rest = Vec::new();
    for pair in query.split('&').filter(|p| !p.is_empty()) {
        match pair.split_once('=').unwrap_or((pair, "")) {
            ("dry_run", v) => {
                dry_run = match v {
                    "true" | "1" | "" => true,
                    "false" | "0" => false,
                    other => return Err(ApiError::Unprocessable(format!("dry_run={other}: expected true or false"))),
                }
            }
            _ => rest.push(pair),
        }
    }
    Ok((dry_run, rest.join("&")))
}

fn settings_from_query(query: &str) -> Result<SettingsInput, ApiError> {
    let uri: Uri =
        format!("/?{query}").parse().map_err(|_| ApiError::Unprocessable("the query string is malformed".into()))?;
    Query::<SettingsInput>::try_from_uri(&uri)
        .map(|q| q.0)
        .map_err(|e| ApiError::Unprocessable(format!("invalid settings: {}", e.body_text())))
}

fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(v) = headers.get(&IDEMPOTENCY_KEY) else { return Ok(None) };
    let key = v.to_str().map_err(|_| ApiError::BadRequest("the Idempotency-Key must be visible ASCII".into()))?;
    if key.is_empty() || key.len() > MAX_IDEMPOTENCY_KEY || !key.bytes().all(|b| b.is_ascii_graphic() || b == b' ') {
        return Err(ApiError::BadRequest(format!(
            "the Idempotency-Key must be 1 to {MAX_IDEMPOTENCY_KEY} visible ASCII characters"
        )));
    }
    Ok(Some(key.to_owned()))
}

fn accepted(r: &JobRecord, replayed: bool) -> Response {
    let mut res = job_response(StatusCode::ACCEPTED, r);
    set(&mut res, header::LOCATION, &wire::job_path(&r.id));
    if replayed {
        set(&mut res, HeaderName::from_static("idempotent-replayed"), "true");
    }
    res
}

async fn submit(State(st): State<Shared>, req: Request) -> Result<Response, ApiError> {
    let query = req.uri().query().unwrap_or("").to_owned();
    let (dry_run, settings_query) = split_dry_run(&query)?;
    let from_query = settings_from_query(&settings_query)?;
    let key = if dry_run { None } else { idempotency_key(req.headers())? };
    let request_id = req.headers().get(&REQUEST_ID).and_then(|v| v.to_str().ok()).map(str::to_owned);
    if !dry_run && st.manager.is_draining() {
        return Err(ApiError::Draining);
    }

    let mut up = upload::read(req, &query, st.config.max_body_bytes).await?;
    if let Some(key) = &key {
        if let Some((existing, fp)) = st.store.by_idempotency_key(key) {
            if fp != up.fingerprint {
                return Err(ApiError::IdempotencyMismatch { existing: existing.to_string() });
            }
            if let Some(r) = st.store.get(existing) {
                return Ok(accepted(&r, true));
            }
        }
    }
    // Refuse before spending CPU on a scene that could not be queued (checked again on submit).
    if !dry_run && !st.manager.has_room() {
        st.metrics.rejected_full.inc();
        return Err(ApiError::QueueFull { capacity: st.config.queue, retry_after: st.config.retry_after });
    }
    let settings = up
        .settings
        .take()
        .unwrap_or_default()
        .overlay(from_query)
        .resolve(&st.config.caps, st.config.max_solve_time)?;
    let fingerprint = up.fingerprint;

    // The permit goes with the work, which cannot be stopped once started: a client that hangs
    // up does not free its slot early.
    let permit =
        st.imports.clone().acquire_owned().await.map_err(|_| ApiError::Internal("import permits closed".into()))?;
    let config = st.config.clone();
    let job_settings = settings.clone();
    let (prepared, summary) = tokio::task::spawn_blocking(move || {
        let out = upload::prepare(up, &job_settings, &config);
        drop(permit);
        out
    })
    .await
    .map_err(|e| ApiError::Internal(format!("import or meshing panicked: {e}")))??;

    if dry_run {
        let view = DryRunView {
            valid: true,
            scene: wire::SceneView::of(&summary),
            settings: wire::SettingsView::of(&settings),
        };
        return Ok((StatusCode::OK, Json(view)).into_response());
    }
    let mut record = JobRecord::new(settings, summary, st.config.retention);
    record.request_id = request_id;
    record.idempotency = key.map(|k| (k, fingerprint));
    match st.manager.submit(record, Arc::new(prepared), Some(fingerprint))? {
        Submitted::New(r) => Ok(accepted(&r, false)),
        Submitted::Replayed(r) => Ok(accepted(&r, true)),
    }
}

async fn list_jobs(State(st): State<Shared>, Params(q): Params<ListQuery>) -> Result<Response, ApiError> {
    let state = match q.state.as_deref() {
        None => None,
        Some(s) => Some(JobState::parse(s).ok_or_else(|| {
            ApiError::Unprocessable(format!(
                "state {s:?} is not one of queued, running, converged, stopped, cancelled, failed"
            ))
        })?),
    };
    let limit = q.limit.unwrap_or(100).min(MAX_LIST);
    let jobs = st
        .store
        .list()
        .iter()
        .rev()
        .filter(|r| state.is_none_or(|s| r.state == s))
        .take(limit)
        .map(|r| JobView::of(r))
        .collect();
    Ok(Json(JobList { jobs }).into_response())
}

async fn get_job(State(st): State<Shared>, Path(id): Path<String>, headers: HeaderMap) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    let r = st.store.get(id).ok_or_else(|| ApiError::NoSuchJob(id.to_string()))?;
    let tag = job_etag(&r);
    if not_modified(&headers, &tag) {
        return Ok(not_modified_response(&tag));
    }
    Ok(job_response(StatusCode::OK, &r))
}

async fn cancel_job(State(st): State<Shared>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    let (r, was_live) = st.manager.cancel(id).ok_or_else(|| ApiError::NoSuchJob(id.to_string()))?;
    Ok(job_response(if was_live { StatusCode::ACCEPTED } else { StatusCode::OK }, &r))
}

async fn delete_job(State(st): State<Shared>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    if st.manager.delete(id) {
        Ok(StatusCode::NO_CONTENT.into_response())
    } else {
        Err(ApiError::NoSuchJob(id.to_string()))
    }
}

/// Why a job has no snapshot to show.
fn no_snapshot(r: &JobRecord) -> ApiError {
    match r.state {
        JobState::Queued => ApiError::NotReady {
            detail: "the job is queued; its first image appears when it starts".into(),
            retry_after: Some(POLL_AFTER),
        },
        JobState::Running => ApiError::NotReady {
            detail: "the job is starting; its first image appears in a moment".into(),
            retry_after: Some(POLL_AFTER),
        },
        s => ApiError::NotReady {
            detail: format!("the job ended ({}) before its first snapshot", s.as_str()),
            retry_after: None,
        },
    }
}

async fn image(st: Shared, id: &str, format: Format, q: ImageQuery, headers: HeaderMap) -> Result<Response, ApiError> {
    let id = job_id(id)?;
    let gone = || ApiError::NoSuchJob(id.to_string());
    let r = st.store.get(id).ok_or_else(gone)?;
    let view = View::resolve(format, &q, &r, &st.config)?;
    let snap = st.store.snapshot(id).ok_or_else(|| no_snapshot(&r))?;
    let tag = view.etag(id, snap.version);
    if not_modified(&headers, &tag) {
        return Ok(not_modified_response(&tag));
    }
    let model = st.store.model(id).ok_or_else(gone)?;
    let version = snap.version;
    let bytes = st.renderer.image(&tag, model, snap, view).await?;
    let ext = if format == Format::Png { "png" } else { "exr" };
    let mut res = ([(header::CONTENT_TYPE, format.mime())], bytes).into_response();
    set(&mut res, header::ETAG, &tag);
    set(&mut res, header::CACHE_CONTROL, "no-cache");
    set(&mut res, header::CONTENT_DISPOSITION, &format!("inline; filename=\"{id}.{ext}\""));
    set(&mut res, HeaderName::from_static("hemirad-snapshot"), &version.to_string());
    Ok(res)
}

async fn image_png(
    State(st): State<Shared>,
    Path(id): Path<String>,
    Params(q): Params<ImageQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    image(st, &id, Format::Png, q, headers).await
}

async fn image_exr(
    State(st): State<Shared>,
    Path(id): Path<String>,
    Params(q): Params<ImageQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    image(st, &id, Format::Exr, q, headers).await
}

async fn report(State(st): State<Shared>, Path(id): Path<String>, headers: HeaderMap) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    let gone = || ApiError::NoSuchJob(id.to_string());
    let r = st.store.get(id).ok_or_else(gone)?;
    let snap = st.store.snapshot(id).ok_or_else(|| no_snapshot(&r))?;
    let tag = format!("\"{id}-s{}-report\"", snap.version);
    if not_modified(&headers, &tag) {
        return Ok(not_modified_response(&tag));
    }
    let model = st.store.model(id).ok_or_else(gone)?;
    let json = st.renderer.report(model, snap).await?;
    let mut res = ([(header::CONTENT_TYPE, "application/json")], json).into_response();
    set(&mut res, header::ETAG, &tag);
    set(&mut res, header::CACHE_CONTROL, "no-cache");
    Ok(res)
}

async fn events(State(st): State<Shared>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    // Subscribe first, then read the record: a change in between is then not missed.
    let rx = st.manager.subscribe(id);
    let r = st.store.get(id).ok_or_else(|| ApiError::NoSuchJob(id.to_string()))?;
    let stream = events::follow(r, rx, st.shutdown.clone(), st.metrics.sse_clients.clone());
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()).into_response())
}

async fn healthz() -> Json<Health> {
    Json(Health { status: "ok" })
}

async fn readyz(State(st): State<Shared>) -> Result<Json<Readiness>, ApiError> {
    if st.manager.is_draining() {
        return Err(ApiError::Draining);
    }
    if !st.manager.has_room() {
        return Err(ApiError::QueueFull { capacity: st.config.queue, retry_after: st.config.retry_after });
    }
    Ok(Json(Readiness {
        status: "ready",
        queued: st.manager.queued(),
        queue_capacity: st.config.queue,
        running: st.manager.running(),
        workers: st.config.workers,
    }))
}

async fn metrics(State(st): State<Shared>) -> Response {
    let mut counts = [0usize; 6];
    for r in st.store.list() {
        if let Some(i) = JobState::ALL.iter().position(|s| *s == r.state) {
            counts[i] += 1;
        }
    }
    ([(header::CONTENT_TYPE, super::metrics::CONTENT_TYPE)], st.metrics.render(counts)).into_response()
}

async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/yaml")], OPENAPI_YAML).into_response()
}

async fn no_route(method: Method, uri: Uri) -> ApiError {
    ApiError::NoRoute { method: method.to_string(), path: uri.path().to_owned() }
}

/// Counts requests by route pattern and status.
async fn count_requests(State(st): State<Shared>, req: Request<Body>, next: Next) -> Response {
    let method = req.method().to_string();
    let route = req.extensions().get::<MatchedPath>().map_or("unmatched", |m| m.as_str()).to_owned();
    let res = next.run(req).await;
    let labels = super::metrics::RouteLabels { method, route, status: res.status().as_u16().to_string() };
    st.metrics.http_requests.get_or_create(&labels).inc();
    res
}
