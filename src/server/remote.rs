//! Views of a running job that another process solves (a shared queue): made from the snapshot
//! its worker last stored. The default image is served as the worker rendered it; any other view
//! is rendered here from the stored per-element values and the job's model, rebuilt once from its
//! submission.

use super::error::ApiError;
use super::images::Variant;
use super::job::JobRecord;
use super::queue::JobQueue;
use super::routes::{no_snapshot, not_modified, not_modified_response, output_response};
use super::upload;
use super::Shared;
use crate::output::Format;
use axum::http::HeaderMap;
use axum::response::Response;
use std::sync::Arc;

/// `GET /v1/jobs/{id}/<output>` of a running job this process does not run.
pub async fn output(
    st: &Shared,
    queue: &Arc<dyn JobQueue>,
    r: &JobRecord,
    variant: Variant,
    headers: &HeaderMap,
) -> Result<Response, ApiError> {
    let id = r.id;
    let version = queue.snapshot_version(id).await?.ok_or_else(|| no_snapshot(r))?;
    let tag = variant.etag(r, version);
    if not_modified(headers, &tag) {
        return Ok(not_modified_response(&tag));
    }
    if variant.format == Format::PNG && variant == Variant::default_for(Format::PNG, r, &st.config)? {
        let (version, image) = queue.snapshot_image(id).await?.ok_or_else(|| no_snapshot(r))?;
        return Ok(output_response(variant.format, id, &variant.etag(r, version), version, image));
    }
    if let Some(bytes) = st.renderer.cached(&tag) {
        return Ok(output_response(variant.format, id, &tag, version, bytes));
    }
    let values = queue.snapshot_values(id).await?.ok_or_else(|| no_snapshot(r))?;
    let live = st.live.entry(id);
    let (store, config, imports, metrics) = (&*st.store, &st.config, &st.imports, &st.metrics);
    let model = live
        .model_or(|| upload::rebuild(store, id, r.settings.clone(), config, imports, metrics))
        .await
        .map_err(|reason| not_here(r, reason))?;
    // A running adaptive job's values may belong to a refined mesh this process does not have.
    let version = values.version;
    let snap = values.of(model.model.clone()).map_err(|reason| not_here(r, reason))?;
    let tag = variant.etag(r, version);
    let bytes = st.renderer.output(&tag, model, Arc::new(snap), variant).await?;
    Ok(output_response(variant.format, id, &tag, version, bytes))
}

fn not_here(r: &JobRecord, reason: String) -> ApiError {
    tracing::warn!(job = %r.id, %reason, "cannot make a view of a job another process runs");
    ApiError::NotReady {
        detail: format!(
            "this view of the running job cannot be made on this node yet ({reason}); it can once the job has finished"
        ),
        retry_after: Some(std::time::Duration::from_secs(1)),
    }
}
