//! The HTTP surface: the router, its middleware and one handler per route.
//!
//! Handlers parse, ask the store or the manager, and answer; CPU work (import, meshing, rendering,
//! reports) goes to blocking threads. [`routes`] lists every route and method, and a test checks it
//! against both this router and `api/openapi.yaml`.

use super::error::{self, ApiError};
use super::events;
use super::images::Variant;
use super::job::{Fingerprint, JobId, JobRecord, JobState, SceneSummary, Snapshot};
use super::live::LiveJob;
use super::manager::Submitted;
use super::upload;
use super::web::{self, Asset};
use super::wire::{
    self, DryRunView, GivenSettings, Health, ImageQuery, JobList, JobView, ListQuery, Readiness, SettingsSchema,
};
use super::Shared;
use crate::cancel::CancelToken;
use crate::output::Format;
use crate::pipeline::Prepared;
use crate::settings::{Caps, Settings, SettingsError};
use axum::body::{Body, Bytes};
use axum::extract::{DefaultBodyLimit, FromRequestParts, MatchedPath, Path, Query, RawQuery, Request, State};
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

/// The routes besides one per output format, as (method, path template). `HEAD` is implied by `GET`.
const FIXED_ROUTES: &[(&str, &str)] = &[
    ("POST", "/v1/jobs"),
    ("GET", "/v1/jobs"),
    ("GET", "/v1/jobs/{id}"),
    ("DELETE", "/v1/jobs/{id}"),
    ("POST", "/v1/jobs/{id}/cancel"),
    ("GET", "/v1/jobs/{id}/events"),
    ("GET", "/healthz"),
    ("GET", "/readyz"),
    ("GET", "/metrics"),
    ("GET", "/openapi.yaml"),
    ("GET", "/v1/settings"),
];

/// Where a job's output in `format` is served.
fn output_route(format: Format) -> String {
    format!("/v1/jobs/{{id}}/{}", format.file_name())
}

/// Every route the service answers, as (method, path template): the fixed ones, a `GET` per
/// output format and one per file of the web page.
pub fn routes() -> Vec<(&'static str, String)> {
    let fixed = FIXED_ROUTES.iter().map(|&(m, p)| (m, p.to_owned()));
    let outputs = Format::ALL.iter().map(|&f| ("GET", output_route(f)));
    fixed.chain(outputs).chain(web::ASSETS.iter().map(|a| ("GET", a.route.to_owned()))).collect()
}

/// The OpenAPI document as it is in the repository, with the default server's limits.
pub const OPENAPI_YAML: &str = include_str!("../../api/openapi.yaml");

/// The OpenAPI document a server with `caps` serves: the repository's, with every setting's range
/// the one [`Settings::bounds`] gives under `caps` (what [`Settings::validate`] checks; the image
/// routes' `width` and `height` refer to the same schemas), so that a generic client generates only
/// values this server accepts. The repository's is the default server's (a test checks it).
pub fn openapi_document(caps: &Caps) -> Result<String, String> {
    let mut doc: serde_json::Value = serde_norway::from_str(OPENAPI_YAML).map_err(|e| e.to_string())?;
    for b in Settings::bounds(caps) {
        let (lo, hi) = if b.exclusive { ("exclusiveMinimum", "exclusiveMaximum") } else { ("minimum", "maximum") };
        for schema in ["SettingsInput", "Settings"] {
            let at = format!("/components/schemas/{schema}/properties/{}", b.name);
            let range = doc.pointer_mut(&at).and_then(serde_json::Value::as_object_mut).ok_or(format!("no {at}"))?;
            range.insert(lo.into(), json_number(b.min));
            range.insert(hi.into(), json_number(b.max));
            if let Some(m) = b.multiple_of {
                range.insert("multipleOf".into(), m.into());
            }
        }
    }
    serde_norway::to_string(&doc).map_err(|e| e.to_string())
}

/// A whole number as a JSON integer (`u64::MAX` exactly, not 1.8e19), anything else as a float.
fn json_number(x: f64) -> serde_json::Value {
    if x.fract() == 0.0 && (0.0..=u64::MAX as f64).contains(&x) {
        serde_json::Value::from(x as u64)
    } else {
        serde_json::Value::from(x)
    }
}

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
    let document = Bytes::from(openapi_document(&config.caps).unwrap_or_else(|e| {
        tracing::error!("the OpenAPI document cannot state this server's limits ({e}); serving the default's");
        OPENAPI_YAML.to_owned()
    }));
    let mut router = Router::new()
        .route("/v1/jobs", post(submit).get(list_jobs))
        .route("/v1/jobs/{id}", get(get_job).delete(delete_job))
        .route("/v1/jobs/{id}/cancel", post(cancel_job))
        .route("/v1/jobs/{id}/events", get(events));
    for &format in Format::ALL {
        let handler = move |State(st): State<Shared>, Path(id): Path<String>, query: RawQuery, headers: HeaderMap| {
            output(st, id, format, query, headers)
        };
        router = router.route(&output_route(format), get(handler));
    }
    for asset in web::ASSETS {
        router = router.route(asset.route, get(move |headers: HeaderMap| page_file(asset, headers)));
    }
    router
        .route("/v1/settings", get(settings_schema))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.yaml", get(move || openapi(document.clone())))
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

/// The job's record, or 404.
async fn record(st: &Shared, raw: &str) -> Result<Arc<JobRecord>, ApiError> {
    let id = job_id(raw)?;
    st.store.get(id).await?.ok_or_else(|| ApiError::NoSuchJob(id.to_string()))
}

/// Whether `If-None-Match` names `tag` (weak comparison, RFC 9110 §13.1.2).
pub(super) fn not_modified(headers: &HeaderMap, tag: &str) -> bool {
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

pub(super) fn not_modified_response(tag: &str) -> Response {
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

fn settings_from_query(query: &str) -> Result<GivenSettings, ApiError> {
    GivenSettings::from_query(query).map_err(|e| ApiError::Unprocessable(format!("invalid settings: {}", e.reason)))
}

fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(v) = headers.get(&IDEMPOTENCY_KEY) else { return Ok(None) };
    let key = v.to_str().map_err(|_| ApiError::BadRequest("the Idempotency-Key must be visible ASCII".into()))?;
    // The document's pattern `^[!-~]+$`: no space, which proxies may fold or trim.
    if key.is_empty() || key.len() > MAX_IDEMPOTENCY_KEY || !key.bytes().all(|b| b.is_ascii_graphic()) {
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
    if !dry_run {
        admit_job(&st)?;
    }
    // Refused before a byte of the body is read beyond the uploads in flight; held until the
    // upload's bytes are dropped (the job queued, or the request failed).
    let _held = st.uploads.admit(upload::declared_length(req.headers()))?;
    let mut up = upload::read(req, &query, st.config.max_body_bytes).await?;
    if let Some(key) = &key {
        if let Some(replay) = replay(&st, key, up.fingerprint).await? {
            return Ok(replay);
        }
    }
    // Refuse before spending CPU on a scene that could not be queued (checked again on submit).
    if !dry_run {
        admit_job(&st)?;
    }
    let part = up.settings.take().unwrap_or_default();
    // The settings part is checked on its own too: a bad value there is refused even where a query
    // parameter of the same name replaces it.
    let in_part = |reason: String| format!("{reason} (in the settings part)");
    part.parse()
        .map_err(|e| ApiError::Unprocessable(format!("invalid settings: {}", in_part(e))))?
        .validate(&st.config.caps)
        .map_err(|e| SettingsError { name: e.name, reason: in_part(e.reason) })?;
    let given = part.then(from_query);
    let parsed = given.parse().map_err(|e| ApiError::Unprocessable(format!("invalid settings: {e}")))?;
    let settings = wire::within_limits(parsed, &st.config.caps, st.config.max_solve_time)?;
    let (fingerprint, source) = (up.fingerprint, up.source());
    let (prepared, summary) = import(&st, up, settings).await?;
    // The settings in force: with the element budget and resolution a time budget chose, so that
    // the job is meshed the same way wherever it is rebuilt.
    let settings = prepared.settings.clone();
    if dry_run {
        let view = DryRunView { valid: true, scene: wire::SceneView::of(&summary), settings };
        return Ok((StatusCode::OK, Json(view)).into_response());
    }
    let mut record = JobRecord::new(settings, summary, st.config.retention);
    record.request_id = request_id;
    record.idempotency = key.map(|k| (k, fingerprint));
    match st.manager.submit(record, Arc::new(prepared), Some(fingerprint), source).await? {
        Submitted::New(r) => Ok(accepted(&r, false)),
        Submitted::Replayed(r) => Ok(accepted(&r, true)),
    }
}

/// Whether a job would be queued now; the refusal if not.
fn admit_job(st: &Shared) -> Result<(), ApiError> {
    if st.manager.is_draining() {
        return Err(ApiError::Draining);
    }
    if !st.manager.has_room() {
        st.metrics.rejected_full.inc();
        return Err(st.manager.queue_full());
    }
    Ok(())
}

/// The earlier job an idempotency key names, if the request is the same.
async fn replay(st: &Shared, key: &str, fingerprint: Fingerprint) -> Result<Option<Response>, ApiError> {
    let Some((existing, fp)) = st.store.find_key(key).await? else { return Ok(None) };
    if fp != fingerprint {
        return Err(ApiError::IdempotencyMismatch { existing: existing.to_string() });
    }
    Ok(st.store.get(existing).await?.map(|r| accepted(&r, true)))
}

/// Imports and meshes an upload on a blocking thread, under an import permit. The work stops (within
/// a fraction of a second) when the client hangs up or the server shuts down; the permit goes with
/// the work, so it is freed only when the work has stopped.
async fn import(st: &Shared, up: upload::Upload, settings: Settings) -> Result<(Prepared, SceneSummary), ApiError> {
    let permit =
        st.imports.clone().acquire_owned().await.map_err(|_| ApiError::Internal("import permits closed".into()))?;
    let config = st.config.clone();
    let cancel = CancelToken::new();
    // Dropped with this future when the client hangs up: the meshing stops too.
    let _on_hang_up = CancelOnDrop(cancel.clone());
    let work = {
        let cancel = cancel.clone();
        tokio::task::spawn_blocking(move || {
            let out = upload::prepare(up, &settings, &config, &cancel);
            drop(permit);
            out
        })
    };
    let joined = tokio::select! {
        joined = work => joined,
        _ = st.shutdown.cancelled() => {
            cancel.cancel();
            return Err(ApiError::Draining);
        }
    };
    joined.map_err(|e| ApiError::Internal(format!("import or meshing panicked: {e}")))?
}

/// Cancels its token when dropped.
struct CancelOnDrop(CancelToken);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.cancel();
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
    let limit = q.limit.unwrap_or(100);
    if limit > MAX_LIST {
        return Err(ApiError::Unprocessable(format!("limit={limit}: at most {MAX_LIST} jobs are listed at once")));
    }
    let jobs = st.store.list(state, limit).await?.iter().map(|r| JobView::of(r)).collect();
    Ok(Json(JobList { jobs }).into_response())
}

async fn get_job(State(st): State<Shared>, Path(id): Path<String>, headers: HeaderMap) -> Result<Response, ApiError> {
    let r = record(&st, &id).await?;
    let tag = job_etag(&r);
    if not_modified(&headers, &tag) {
        return Ok(not_modified_response(&tag));
    }
    Ok(job_response(StatusCode::OK, &r))
}

async fn cancel_job(State(st): State<Shared>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    let (r, was_live) = st.manager.cancel(id).await?.ok_or_else(|| ApiError::NoSuchJob(id.to_string()))?;
    Ok(job_response(if was_live { StatusCode::ACCEPTED } else { StatusCode::OK }, &r))
}

async fn delete_job(State(st): State<Shared>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    if st.manager.delete(id).await? {
        Ok(StatusCode::NO_CONTENT.into_response())
    } else {
        Err(ApiError::NoSuchJob(id.to_string()))
    }
}

/// Why a job has no snapshot to show.
pub(super) fn no_snapshot(r: &JobRecord) -> ApiError {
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

/// A finished job's stored output, if the store kept one; a store that fails to read it is
/// counted and logged, and the output is made again instead.
async fn stored(st: &Shared, id: JobId, format: Format) -> Option<Bytes> {
    match st.store.result(id, format).await {
        Ok(bytes) => bytes,
        Err(e) => {
            st.metrics.storage_errors.inc();
            tracing::error!(job = %id, error = %e, "cannot read a stored result; making it again");
            None
        }
    }
}

/// The snapshot and model that outputs are made from: the live ones, or for a finished job that a
/// restarted server loaded, the ones restored from what the store kept, once per job, by the first
/// request that needs them.
async fn view_inputs(st: &Shared, r: &JobRecord) -> Result<(Arc<Snapshot>, Arc<Prepared>), ApiError> {
    if let Some(live) = st.live.get(r.id) {
        if let (Some(snap), Some(model)) = (live.snapshot(), live.model()) {
            return Ok((snap, model));
        }
    }
    if !r.state.is_terminal() || r.snapshot == 0 {
        return Err(no_snapshot(r));
    }
    let live = st.live.entry(r.id);
    let restored = restore(st, r, &live).await;
    // Deleted meanwhile: its entry must not outlive it.
    if st.store.get(r.id).await?.is_none() {
        st.live.remove(r.id);
        return Err(ApiError::NoSuchJob(r.id.to_string()));
    }
    restored.map_err(|reason| {
        tracing::warn!(job = %r.id, %reason, "cannot rebuild a restored job's views");
        ApiError::NotReady {
            detail: format!("this view of the job cannot be made after the server restarted: {reason}"),
            retry_after: None,
        }
    })
}

/// A finished job's final snapshot and model from the store: the model meshed again from its
/// submission (and, for adaptive meshing, refined again: the kept values belong to the refined
/// mesh), the values read back and joined with it.
async fn restore(st: &Shared, r: &JobRecord, live: &LiveJob) -> Result<(Arc<Snapshot>, Arc<Prepared>), String> {
    let id = r.id;
    let (store, config, imports, metrics) = (&*st.store, &st.config, &st.imports, &st.metrics);
    let model = live.model_or(|| upload::rebuild(store, id, r.settings.clone(), config, imports, metrics)).await?;
    let snap = live
        .snapshot_or(|| async {
            let kept = st.store.final_snapshot(id).await.map_err(|e| e.to_string())?;
            let kept = kept.ok_or_else(|| "its final snapshot was not kept".to_string())?;
            let permit = imports.clone().acquire_owned().await.map_err(|_| "import permits closed".to_string())?;
            let prepared = model.clone();
            let solved = tokio::task::spawn_blocking(move || {
                let solved = crate::pipeline::solved_model(&prepared);
                drop(permit);
                solved
            })
            .await
            .map_err(|e| format!("refining the scene again failed: {e}"))?;
            kept.of(solved).map(Arc::new)
        })
        .await?;
    Ok((snap, model))
}

pub(super) fn output_response(format: Format, id: JobId, tag: &str, version: u64, bytes: Bytes) -> Response {
    let mut res = ([(header::CONTENT_TYPE, format.mime())], bytes).into_response();
    set(&mut res, header::ETAG, tag);
    set(&mut res, header::CACHE_CONTROL, "no-cache");
    if format.spec().sized {
        let name = format!("inline; filename=\"{id}.{}\"", format.extension());
        set(&mut res, header::CONTENT_DISPOSITION, &name);
        set(&mut res, HeaderName::from_static("hemirad-snapshot"), &version.to_string());
    }
    res
}

/// `GET /v1/jobs/{id}/<output>`: the job's latest snapshot in `format`, in the view the query asks
/// for (formats that depend on no view take no query).
async fn output(
    st: Shared,
    id: String,
    format: Format,
    RawQuery(query): RawQuery,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let q = if format.depends_on_view() { view_query(query.as_deref())? } else { ImageQuery::default() };
    let r = record(&st, &id).await?;
    let id = r.id;
    let variant = Variant::resolve(format, &q, &r, &st.config)?;
    // A finished job's default variant is its stored result (where the store keeps one), byte for
    // byte, across restarts.
    if r.state.is_terminal() && variant == Variant::default_for(format, &r, &st.config)? {
        let tag = variant.etag(&r, r.snapshot);
        if not_modified(&headers, &tag) {
            return Ok(not_modified_response(&tag));
        }
        if let Some(bytes) = stored(&st, id, format).await {
            return Ok(output_response(format, id, &tag, r.snapshot, bytes));
        }
    }
    if let Some(snap) = st.live.get(id).and_then(|l| l.snapshot()) {
        let tag = variant.etag(&r, snap.version);
        if not_modified(&headers, &tag) {
            return Ok(not_modified_response(&tag));
        }
    } else if let (false, Some(queue)) = (r.state.is_terminal(), st.manager.shared_queue()) {
        // Another process runs the job: its stored snapshot.
        return super::remote::output(&st, queue, &r, variant, &headers).await;
    }
    let (snap, model) = view_inputs(&st, &r).await?;
    let tag = variant.etag(&r, snap.version);
    if not_modified(&headers, &tag) {
        return Ok(not_modified_response(&tag));
    }
    let version = snap.version;
    let bytes = st.renderer.output(&tag, model, snap, variant).await?;
    Ok(output_response(format, id, &tag, version, bytes))
}

fn view_query(raw: Option<&str>) -> Result<ImageQuery, ApiError> {
    let uri: Uri = format!("/?{}", raw.unwrap_or(""))
        .parse()
        .map_err(|_| ApiError::Unprocessable("the query string is malformed".into()))?;
    Query::<ImageQuery>::try_from_uri(&uri)
        .map(|q| q.0)
        .map_err(|e| ApiError::Unprocessable(format!("invalid query parameters: {}", e.body_text())))
}

async fn events(State(st): State<Shared>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    let (r, rx) = st.manager.follow(id).await?.ok_or_else(|| ApiError::NoSuchJob(id.to_string()))?;
    let stream = events::follow(r, rx, st.shutdown.clone(), st.metrics.sse_clients.clone());
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()).into_response())
}

pub(super) async fn healthz() -> Json<Health> {
    Json(Health { status: "ok" })
}

pub(super) async fn readyz(State(st): State<Shared>) -> Result<Json<Readiness>, ApiError> {
    if st.manager.is_draining() {
        return Err(ApiError::Draining);
    }
    st.store.health().await?;
    if !st.manager.has_room() {
        return Err(st.manager.queue_full());
    }
    Ok(Json(Readiness {
        status: "ready",
        queued: st.manager.queued(),
        queue_capacity: st.config.queue,
        running: st.manager.running(),
        workers: st.config.workers,
    }))
}

pub(super) async fn metrics(State(st): State<Shared>) -> Result<Response, ApiError> {
    let counts = st.store.count().await?;
    Ok(([(header::CONTENT_TYPE, super::metrics::CONTENT_TYPE)], st.metrics.render(counts)).into_response())
}

async fn openapi(document: Bytes) -> Response {
    ([(header::CONTENT_TYPE, "application/yaml")], document).into_response()
}

/// `GET /v1/settings`: the settings form's source (see [`SettingsSchema`]).
async fn settings_schema(State(st): State<Shared>) -> Json<SettingsSchema> {
    Json(SettingsSchema::of(&st.config.caps, st.config.max_solve_time))
}

/// A file of the web page, gzip-encoded where the browser accepts it, revalidated on every use
/// (`no-cache`: a new binary may bring new bytes under the same name) and `304` while the
/// browser's copy is current.
async fn page_file(asset: &'static Asset, headers: HeaderMap) -> Response {
    let accept = headers.get(header::ACCEPT_ENCODING).and_then(|v| v.to_str().ok()).map(str::to_owned);
    // The first gzip request of a file encodes it: off the async threads.
    let rep = tokio::task::spawn_blocking(move || asset.representation(accept.as_deref()))
        .await
        .unwrap_or_else(|_| asset.representation(None));
    if not_modified(&headers, rep.etag) {
        let mut res = not_modified_response(rep.etag);
        set(&mut res, header::VARY, "accept-encoding");
        return res;
    }
    let mut res = ([(header::CONTENT_TYPE, asset.media_type())], rep.bytes).into_response();
    set(&mut res, header::ETAG, rep.etag);
    set(&mut res, header::VARY, "accept-encoding");
    if rep.gzip {
        set(&mut res, header::CONTENT_ENCODING, "gzip");
    }
    set(&mut res, header::CACHE_CONTROL, "no-cache");
    set(&mut res, header::X_CONTENT_TYPE_OPTIONS, "nosniff");
    if asset.media_type().starts_with("text/html") {
        set(&mut res, header::CONTENT_SECURITY_POLICY, &web::CONTENT_SECURITY_POLICY);
        set(&mut res, header::REFERRER_POLICY, "no-referrer");
    }
    res
}

pub(super) async fn no_route(method: Method, uri: Uri) -> ApiError {
    ApiError::NoRoute { method: method.to_string(), path: uri.path().to_owned() }
}

/// Counts requests by route pattern and status.
pub(super) async fn count_requests(State(st): State<Shared>, req: Request<Body>, next: Next) -> Response {
    let method = req.method().to_string();
    let route = req.extensions().get::<MatchedPath>().map_or("unmatched", |m| m.as_str()).to_owned();
    let res = next.run(req).await;
    let labels = super::metrics::RouteLabels { method, route, status: res.status().as_u16().to_string() };
    st.metrics.http_requests.get_or_create(&labels).inc();
    res
}
