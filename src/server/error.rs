//! The service's one error type and its RFC 9457 `application/problem+json` form.
//!
//! Every handler returns [`ApiError`]; it is turned into a response only here. Client errors keep
//! their status and a `detail` that says what to change; internal errors become a 500 whose cause
//! goes to the log, never to the client. [`normalize`] gives the responses that axum and tower-http
//! make on their own (405, a 408 timeout, a caught panic) the same problem form.

use super::config::DEFAULT_RETRY_AFTER_SECS;
use super::store::StoreError;
use crate::pipeline::PipelineError;
use crate::scene::SceneError;
use crate::settings::SettingsError;
use axum::body::Body;
use axum::http::{header, HeaderValue, Response, StatusCode};
use axum::response::IntoResponse;
use serde::Serialize;
use std::time::Duration;
use thiserror::Error;

/// The media type of every error body.
pub const PROBLEM_JSON: &str = "application/problem+json";

#[derive(Debug, Error)]
pub enum ApiError {
    #[error("there is no job {0}")]
    NoSuchJob(String),
    #[error("no route {method} {path}")]
    NoRoute { method: String, path: String },
    #[error("the request body is larger than the limit of {limit} bytes")]
    BodyTooLarge { limit: usize },
    #[error("unsupported media type {got:?}: send model/gltf-binary (.glb), model/gltf+json (.gltf with data: URIs) or multipart/form-data (.gltf plus the files it names)")]
    UnsupportedMediaType { got: String },
    #[error("{0}")]
    BadRequest(String),
    /// A setting out of range or malformed.
    #[error("invalid setting {0}")]
    Settings(SettingsError),
    /// The upload is not a usable glTF scene.
    #[error("{0}")]
    Scene(SceneError),
    #[error("{0}")]
    Unprocessable(String),
    #[error("the Idempotency-Key was used for job {existing} with a different request")]
    IdempotencyMismatch { existing: String },
    /// The job exists but has no image or report yet (or never will).
    #[error("{detail}")]
    NotReady { detail: String, retry_after: Option<Duration> },
    #[error("the job queue is full ({capacity} jobs waiting); retry later")]
    QueueFull { capacity: usize, retry_after: Duration },
    #[error("the server holds {capacity} jobs and none has finished; retry later")]
    StoreFull { capacity: usize, retry_after: Duration },
    #[error("the server is receiving as many uploads as it takes at once; retry later")]
    UploadsBusy { retry_after: Duration },
    #[error("the server is shutting down and accepts no new jobs")]
    Draining,
    /// The store failed a read or write. The cause (paths, OS error) is logged, not sent.
    #[error("the server cannot store jobs at the moment (its storage failed); retry later")]
    Storage { cause: String, retry_after: Duration },
    /// Something that is our fault. The message is logged, not sent.
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<PipelineError> for ApiError {
    fn from(e: PipelineError) -> Self {
        match e {
            PipelineError::Scene(s) => ApiError::Scene(s),
            PipelineError::Settings(s) => ApiError::Settings(s),
            other => ApiError::Unprocessable(other.to_string()),
        }
    }
}

impl From<StoreError> for ApiError {
    /// A store that failed a read or write: 503, retry after the default wait.
    fn from(e: StoreError) -> Self {
        ApiError::Storage { cause: e.0, retry_after: Duration::from_secs(DEFAULT_RETRY_AFTER_SECS) }
    }
}

impl From<SettingsError> for ApiError {
    fn from(e: SettingsError) -> Self {
        ApiError::Settings(e)
    }
}

/// An RFC 9457 problem object with hemirad's extension members.
#[derive(Debug, Serialize)]
pub struct Problem {
    /// A URN naming the kind of problem, stable for clients to match on.
    #[serde(rename = "type")]
    pub kind: String,
    pub title: String,
    pub status: u16,
    pub detail: String,
    /// The configured limit that was exceeded, where there is one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub limit: Option<u64>,
    /// The setting at fault, for invalid settings.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub setting: Option<&'static str>,
}

impl ApiError {
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::NoSuchJob(_) | ApiError::NoRoute { .. } => StatusCode::NOT_FOUND,
            ApiError::BodyTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType { .. } => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::Settings(_)
            | ApiError::Scene(_)
            | ApiError::Unprocessable(_)
            | ApiError::IdempotencyMismatch { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::NotReady { .. } => StatusCode::CONFLICT,
            ApiError::QueueFull { .. }
            | ApiError::StoreFull { .. }
            | ApiError::UploadsBusy { .. }
            | ApiError::Draining
            | ApiError::Storage { .. } => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The problem `type` suffix.
    fn kind(&self) -> &'static str {
        match self {
            ApiError::NoSuchJob(_) => "no-such-job",
            ApiError::NoRoute { .. } => "no-route",
            ApiError::BodyTooLarge { .. } => "body-too-large",
            ApiError::UnsupportedMediaType { .. } => "unsupported-media-type",
            ApiError::BadRequest(_) => "bad-request",
            ApiError::Settings(_) => "invalid-setting",
            ApiError::Scene(SceneError::TooLarge { .. }) => "scene-too-large",
            ApiError::Scene(_) => "invalid-scene",
            ApiError::Unprocessable(_) => "unprocessable",
            ApiError::IdempotencyMismatch { .. } => "idempotency-key-reused",
            ApiError::NotReady { .. } => "not-ready",
            ApiError::QueueFull { .. } => "queue-full",
            ApiError::StoreFull { .. } => "store-full",
            ApiError::UploadsBusy { .. } => "uploads-busy",
            ApiError::Draining => "shutting-down",
            ApiError::Storage { .. } => "storage-unavailable",
            ApiError::Internal(_) => "internal",
        }
    }

    fn retry_after(&self) -> Option<Duration> {
        match self {
            ApiError::QueueFull { retry_after, .. }
            | ApiError::StoreFull { retry_after, .. }
            | ApiError::UploadsBusy { retry_after }
            | ApiError::Storage { retry_after, .. } => Some(*retry_after),
            ApiError::NotReady { retry_after, .. } => *retry_after,
            ApiError::Draining => Some(Duration::from_secs(1)),
            _ => None,
        }
    }

    pub fn problem(&self) -> Problem {
        let status = self.status();
        let detail = match self {
            ApiError::Internal(_) => {
                "an internal error occurred; the server log has the details under this response's x-request-id"
                    .to_owned()
            }
            other => other.to_string(),
        };
        let limit = match self {
            ApiError::BodyTooLarge { limit } => Some(*limit as u64),
            ApiError::Scene(SceneError::TooLarge { limit, .. }) => Some(*limit),
            ApiError::QueueFull { capacity, .. } | ApiError::StoreFull { capacity, .. } => Some(*capacity as u64),
            _ => None,
        };
        Problem {
            kind: format!("urn:hemirad:problem:{}", self.kind()),
            title: status.canonical_reason().unwrap_or("Error").to_owned(),
            status: status.as_u16(),
            detail,
            limit,
            setting: match self {
                ApiError::Settings(e) => Some(e.name),
                _ => None,
            },
        }
    }
}

/// Serialises a problem into a response.
pub fn problem_response(problem: &Problem, retry_after: Option<Duration>) -> Response<Body> {
    let body = serde_json::to_vec(problem).unwrap_or_else(|_| b"{}".to_vec());
    let mut res = Response::new(Body::from(body));
    *res.status_mut() = StatusCode::from_u16(problem.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
    res.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    if let Some(d) = retry_after {
        // Whole seconds, at least 1 (RFC 9110 §10.2.3).
        res.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from(d.as_secs().max(1)));
    }
    res
}

impl IntoResponse for ApiError {
    fn into_response(self) -> axum::response::Response {
        if let ApiError::Internal(cause) = &self {
            tracing::error!(%cause, "internal error");
        } else if let ApiError::Storage { cause, .. } = &self {
            tracing::error!(%cause, "storage error");
        } else if self.status().is_server_error() {
            tracing::warn!(error = %self, "request refused");
        } else {
            tracing::info!(error = %self, "request failed");
        }
        problem_response(&self.problem(), self.retry_after())
    }
}

/// Most text kept from a plain-text error body made by a layer, bytes.
const PLAIN_DETAIL_BYTES: usize = 1024;

/// Middleware: any error response that is not yet problem+json (axum's 405, tower-http's 408 or a
/// caught panic's 500) is rewritten as one, keeping its status and headers such as `Allow`.
pub async fn normalize(res: axum::response::Response) -> axum::response::Response {
    let status = res.status();
    let is_problem = res
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with(PROBLEM_JSON));
    if !(status.is_client_error() || status.is_server_error()) || is_problem {
        return res;
    }
    let (mut parts, body) = res.into_parts();
    let text = match axum::body::to_bytes(body, PLAIN_DETAIL_BYTES).await {
        Ok(b) => String::from_utf8_lossy(&b).trim().to_owned(),
        Err(_) => String::new(),
    };
    let detail = match status {
        StatusCode::METHOD_NOT_ALLOWED => {
            "this resource does not support that method; the Allow header lists those it does".to_owned()
        }
        StatusCode::REQUEST_TIMEOUT => "the request was not answered in time".to_owned(),
        StatusCode::INTERNAL_SERVER_ERROR => {
            // A caught panic: its message may name internals, so it is logged and not sent.
            tracing::error!(body = %text, "a handler failed");
            "an internal error occurred; the server log has the details under this response's x-request-id".to_owned()
        }
        _ if !text.is_empty() => text,
        _ => status.canonical_reason().unwrap_or("error").to_owned(),
    };
    let kind = match status {
        StatusCode::METHOD_NOT_ALLOWED => "method-not-allowed",
        StatusCode::REQUEST_TIMEOUT => "timeout",
        StatusCode::PAYLOAD_TOO_LARGE => "body-too-large",
        StatusCode::INTERNAL_SERVER_ERROR => "internal",
        _ => "http",
    };
    let problem = Problem {
        kind: format!("urn:hemirad:problem:{kind}"),
        title: status.canonical_reason().unwrap_or("Error").to_owned(),
        status: status.as_u16(),
        detail,
        limit: None,
        setting: None,
    };
    let fresh = problem_response(&problem, None);
    let (fresh_parts, fresh_body) = fresh.into_parts();
    parts.headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    parts.headers.remove(header::CONTENT_LENGTH);
    drop(fresh_parts);
    Response::from_parts(parts, fresh_body)
}
