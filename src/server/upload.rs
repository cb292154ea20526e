//! Reading a submission: the media type, the body under its size limit, multipart parts, and the
//! import and meshing of the scene.
//!
//! Three bodies are accepted: a `.glb` (`model/gltf-binary`), a self-contained `.gltf`
//! (`model/gltf+json`, buffers as `data:` URIs) and `multipart/form-data` with a part named `scene`
//! (the `.gltf` or `.glb`), any number of file parts that the scene refers to by relative URI (named
//! by their `filename`, which may contain `/`), and an optional `settings` part of JSON. URIs
//! resolve only to parts of the same upload ([`MapResolver`]); the URI parser refuses absolute
//! paths, `..` and every scheme but `data:`, so an upload can never reach the server's files or the
//! network.

use super::config::Config;
use super::error::ApiError;
use super::job::{Fingerprint, JobId, SceneSummary, Source, SourceKind};
use super::metrics::Metrics;
use super::store::Persistence;
use super::wire::GivenSettings;
use crate::cancel::CancelToken;
use crate::pipeline::{self, Prepared};
use crate::scene::{self, MapResolver, NoExternal, Resolve};
use crate::settings::Settings;
use axum::body::{Body, Bytes};
use axum::extract::{FromRequest, Multipart, Request};
use axum::http::{header, HeaderMap, StatusCode};
use futures_util::StreamExt;
use sha2::{Digest, Sha256};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

pub const GLB: &str = "model/gltf-binary";
pub const GLTF: &str = "model/gltf+json";
pub const MULTIPART: &str = "multipart/form-data";
/// Most parts in one multipart upload: a Blender export has a `.gltf`, a `.bin` and a handful of
/// textures; thousands of parts would only be a way to make us work.
pub const MAX_PARTS: usize = 256;

/// The files a scene may refer to.
pub enum Files {
    None,
    Parts(MapResolver),
}

impl Files {
    fn resolver(&self) -> &dyn Resolve {
        match self {
            Files::None => &NoExternal,
            Files::Parts(m) => m,
        }
    }
}

/// A submission, read but not yet parsed as glTF.
pub struct Upload {
    pub kind: SourceKind,
    /// The scene's name in messages.
    pub file: String,
    pub scene: Bytes,
    pub files: Files,
    /// The multipart file parts as sent (`files` holds a copy of each, since the resolver owns its
    /// bytes), kept so that the store can save the submission.
    pub parts: Vec<(String, Bytes)>,
    /// Settings from a multipart `settings` part.
    pub settings: Option<GivenSettings>,
    /// Identifies the request for `Idempotency-Key`: media type, query, parts and bytes.
    pub fingerprint: Fingerprint,
}

/// The media type without parameters, lower-cased.
fn essence(headers: &HeaderMap) -> String {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .map(|v| v.trim().to_ascii_lowercase())
        .unwrap_or_default()
}

/// Feeds `bytes` to `hash` with a length prefix, so that concatenations cannot collide.
fn feed(hash: &mut Sha256, bytes: &[u8]) {
    hash.update((bytes.len() as u64).to_le_bytes());
    hash.update(bytes);
}

/// How much of a refused body is still read and thrown away, bytes, and for how long at most.
/// Closing a connection with unread request bytes makes the kernel reset it, and most clients
/// then report a broken pipe instead of our 413; reading a little more lets a client that is
/// slightly over the limit see the answer, while a huge upload just gets its connection closed.
const DRAIN_BYTES: usize = 8 << 20;
const DRAIN_TIME: std::time::Duration = std::time::Duration::from_secs(2);

/// Reads and discards up to [`DRAIN_BYTES`] of what is left of a refused body.
async fn drain(mut stream: axum::body::BodyDataStream) {
    let mut left = DRAIN_BYTES;
    let _ = tokio::time::timeout(DRAIN_TIME, async {
        while let Some(Ok(chunk)) = stream.next().await {
            if chunk.len() >= left {
                return;
            }
            left -= chunk.len();
        }
    })
    .await;
}

/// Reads the whole body, refusing it as soon as it passes `limit` bytes.
async fn read_limited(body: Body, limit: usize) -> Result<Bytes, ApiError> {
    let mut stream = body.into_data_stream();
    let mut buf = Vec::new();
    while let Some(chunk) = stream.next().await {
        let chunk = chunk.map_err(|e| ApiError::BadRequest(format!("the request body could not be read: {e}")))?;
        if buf.len() + chunk.len() > limit {
            drop(buf);
            drain(stream).await;
            return Err(ApiError::BodyTooLarge { limit });
        }
        buf.extend_from_slice(&chunk);
    }
    Ok(Bytes::from(buf))
}

/// Reads a submission. `query` is the raw query string (part of the fingerprint).
pub async fn read(req: Request, query: &str, limit: usize) -> Result<Upload, ApiError> {
    let kind = essence(req.headers());
    let declared = declared_length(req.headers());
    if let Some(n) = declared.filter(|&n| n > limit as u64) {
        // Reading on helps only a client that would finish sending within the drain budget; one
        // that declares far more gets its answer at once.
        if n <= (limit + DRAIN_BYTES) as u64 {
            drain(req.into_body().into_data_stream()).await;
        }
        return Err(ApiError::BodyTooLarge { limit });
    }
    let mut hash = Sha256::new();
    feed(&mut hash, kind.as_bytes());
    feed(&mut hash, query.as_bytes());
    let (source_kind, file, scene, files, parts, settings) = match kind.as_str() {
        GLB | GLTF => {
            let body = read_limited(req.into_body(), limit).await?;
            feed(&mut hash, &body);
            let (k, name) =
                if kind == GLB { (SourceKind::Glb, "upload.glb") } else { (SourceKind::Gltf, "upload.gltf") };
            (k, name.to_owned(), body, Files::None, Vec::new(), None)
        }
        MULTIPART => {
            let (file, scene, files, parts, settings) = read_multipart(req, &mut hash, limit).await?;
            (SourceKind::Multipart, file, scene, files, parts, settings)
        }
        "" => return Err(ApiError::UnsupportedMediaType { got: "(none)".into() }),
        other => return Err(ApiError::UnsupportedMediaType { got: other.to_owned() }),
    };
    if scene.is_empty() {
        return Err(ApiError::Scene(crate::scene::SceneError::Parse { file, reason: "the file is empty".into() }));
    }
    Ok(Upload { kind: source_kind, file, scene, files, parts, settings, fingerprint: hash.finalize().into() })
}

impl Upload {
    /// The submission as a store keeps it (cheap: the bytes are shared).
    pub fn source(&self) -> Source {
        Source { kind: self.kind, file: self.file.clone(), scene: self.scene.clone(), parts: self.parts.clone() }
    }

    /// An upload rebuilt from a kept submission, to import it again.
    pub fn from_source(source: Source) -> Result<Upload, String> {
        let files = match source.kind {
            SourceKind::Glb | SourceKind::Gltf => Files::None,
            SourceKind::Multipart => {
                let mut map = MapResolver::new();
                for (name, bytes) in &source.parts {
                    map.insert(name, bytes.to_vec()).map_err(|reason| format!("file part {name:?}: {reason}"))?;
                }
                Files::Parts(map)
            }
        };
        Ok(Upload {
            kind: source.kind,
            file: source.file,
            scene: source.scene,
            files,
            parts: Vec::new(),
            settings: None,
            fingerprint: [0; 32],
        })
    }
}

fn multipart_error(e: axum::extract::multipart::MultipartError, limit: usize) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::BodyTooLarge { limit }
    } else {
        ApiError::BadRequest(format!("malformed multipart/form-data body: {}", e.body_text()))
    }
}

async fn read_multipart(
    req: Request,
    hash: &mut Sha256,
    limit: usize,
) -> Result<(String, Bytes, Files, Vec<(String, Bytes)>, Option<GivenSettings>), ApiError> {
    let mut form = Multipart::from_request(req, &())
        .await
        .map_err(|e| ApiError::BadRequest(format!("malformed multipart/form-data request: {}", e.body_text())))?;
    let mut scene: Option<(String, Bytes)> = None;
    let mut settings = None;
    let mut files = MapResolver::new();
    let mut names = std::collections::HashSet::new();
    let mut kept = Vec::new();
    let mut parts = 0usize;
    while let Some(field) = form.next_field().await.map_err(|e| multipart_error(e, limit))? {
        parts += 1;
        if parts > MAX_PARTS {
            return Err(ApiError::Unprocessable(format!("the upload has more than {MAX_PARTS} parts")));
        }
        let name = field.name().unwrap_or("").to_owned();
        let file_name = field.file_name().map(str::to_owned);
        let bytes = field.bytes().await.map_err(|e| multipart_error(e, limit))?;
        feed(hash, name.as_bytes());
        feed(hash, file_name.as_deref().unwrap_or("").as_bytes());
        feed(hash, &bytes);
        match name.as_str() {
            "settings" => {
                let s = GivenSettings::from_json(&bytes).map_err(|e| {
                    ApiError::Unprocessable(format!("the settings part is not valid settings JSON: {e}"))
                })?;
                settings = Some(s);
            }
            "scene" => {
                if scene.is_some() {
                    return Err(ApiError::Unprocessable("the upload has more than one `scene` part".into()));
                }
                scene = Some((file_name.unwrap_or_else(|| "scene".to_owned()), bytes));
            }
            _ => {
                // A referenced file: the name its URI will use is the part's filename.
                let Some(path) = file_name.filter(|f| !f.is_empty()).or((!name.is_empty()).then_some(name)) else {
                    return Err(ApiError::Unprocessable("a file part has neither a filename nor a name".into()));
                };
                if !names.insert(path.clone()) {
                    return Err(ApiError::Unprocessable(format!("two parts are named {path:?}")));
                }
                files
                    .insert(&path, bytes.to_vec())
                    .map_err(|reason| ApiError::Unprocessable(format!("file part {path:?}: {reason}")))?;
                kept.push((path, bytes));
            }
        }
    }
    let Some((file, bytes)) = scene else {
        return Err(ApiError::Unprocessable(
            "the multipart upload has no part named `scene` (the .gltf or .glb file)".into(),
        ));
    };
    Ok((file, bytes, Files::Parts(files), kept, settings))
}

/// The JSON of a glTF file: all of a `.gltf`, the JSON chunk of a `.glb` (as far as it is there).
fn gltf_json(bytes: &[u8]) -> &[u8] {
    if bytes.len() >= 20 && bytes.starts_with(b"glTF") && bytes.get(16..20) == Some(b"JSON") {
        let mut len = [0u8; 4];
        len.copy_from_slice(&bytes[12..16]);
        let end = 20usize.saturating_add(u32::from_le_bytes(len) as usize).min(bytes.len());
        return &bytes[20..end];
    }
    bytes
}

/// Counts the objects (`{`) in JSON text, outside strings: one pass, no allocation. Every object
/// the glTF reader builds costs a few hundred bytes, so this bounds its memory before it starts.
pub fn count_json_objects(json: &[u8]) -> u64 {
    let (mut n, mut in_string, mut escaped) = (0u64, false, false);
    for &b in json {
        if in_string {
            match b {
                _ if escaped => escaped = false,
                b'\\' => escaped = true,
                b'"' => in_string = false,
                _ => {}
            }
        } else {
            match b {
                b'"' => in_string = true,
                b'{' => n += 1,
                _ => {}
            }
        }
    }
    n
}

/// Imports and meshes an upload (CPU work: call from a blocking thread). The upload's bytes are
/// dropped when this returns; only the mesh stays.
pub fn prepare(
    upload: Upload,
    settings: &Settings,
    config: &Config,
    cancel: &CancelToken,
) -> Result<(Prepared, SceneSummary), ApiError> {
    let Upload { file, scene: bytes, files, parts, .. } = upload;
    drop(parts);
    // The glTF reader holds every JSON object as a struct of a few hundred bytes: 1 MB of `{},`
    // would become 100 MB. Count them first.
    let objects = count_json_objects(gltf_json(&bytes));
    if objects > config.max_gltf_objects as u64 {
        return Err(ApiError::Scene(crate::scene::SceneError::TooLarge {
            file,
            what: "the number of JSON objects in the glTF".into(),
            actual: objects,
            limit: config.max_gltf_objects as u64,
        }));
    }
    let t = Instant::now();
    let interrupted = || cancel.is_cancelled();
    let scene = scene::load_slice_until(&bytes, files.resolver(), &file, &config.import, &interrupted)
        .map_err(ApiError::Scene)?;
    let import_seconds = t.elapsed().as_secs_f64();
    // The scene IR is all meshing needs; the upload is freed before the (larger) mesh is built.
    drop((bytes, files));
    let prepared = pipeline::prepare(scene, settings, &config.caps, import_seconds, cancel)?;
    let summary = SceneSummary::of(&prepared, &file);
    Ok((prepared, summary))
}

/// Rebuilds a stored job's model from the submission the store kept, on a blocking thread under an
/// import permit. Import and meshing are deterministic, so this is the model the job had.
pub async fn rebuild(
    store: &dyn Persistence,
    id: JobId,
    settings: Settings,
    config: &Arc<Config>,
    imports: &Arc<Semaphore>,
    metrics: &Metrics,
) -> Result<Prepared, String> {
    let source = store.submission(id).await.map_err(|e| e.to_string())?.ok_or("the job's submission was not kept")?;
    // Settings kept before meshing versions were recorded name none: they were meshed by version 1.
    let settings = Settings { meshing: settings.meshing.or(Some(crate::settings::UNRECORDED_MESHING)), ..settings };
    let permit = imports.clone().acquire_owned().await.map_err(|_| "import permits closed".to_string())?;
    if config.faults.stall_next_rebuild.swap(false, Ordering::SeqCst) {
        config.faults.release_rebuild.notified().await;
    }
    let config = config.clone();
    let built = tokio::task::spawn_blocking(move || {
        let out = Upload::from_source(source)
            .and_then(|u| prepare(u, &settings, &config, &CancelToken::new()).map_err(|e| e.to_string()));
        drop(permit);
        out
    })
    .await
    .map_err(|e| {
        tracing::error!(job = %id, error = %e, "rebuilding a job's scene panicked");
        format!("rebuilding the scene failed: {e}")
    })??;
    metrics.rebuilt.inc();
    Ok(built.0)
}

/// Bounds what uploads in flight hold: how many are read at once, and the bytes they may take
/// (each reserves its declared length, or the body limit if it declares none, until its request
/// ends). A submission beyond either is refused before its body is read.
pub struct UploadBudget {
    count: Arc<Semaphore>,
    kib: Arc<Semaphore>,
    max_body: usize,
    retry_after: std::time::Duration,
}

/// An upload's share of the [`UploadBudget`], returned when dropped.
pub struct UploadPermit {
    _count: OwnedSemaphorePermit,
    _kib: OwnedSemaphorePermit,
}

/// Budget bytes are counted in KiB, so a semaphore's `u32` permits cover any body.
fn kib(bytes: usize) -> usize {
    bytes.div_ceil(1024)
}

impl UploadBudget {
    pub fn new(config: &Config) -> UploadBudget {
        UploadBudget {
            count: Arc::new(Semaphore::new(config.max_uploads)),
            kib: Arc::new(Semaphore::new(kib(config.upload_budget_bytes))),
            max_body: config.max_body_bytes,
            retry_after: config.retry_after,
        }
    }

    /// Admits an upload of `declared` bytes (its `Content-Length`), or refuses it at once.
    pub fn admit(&self, declared: Option<u64>) -> Result<UploadPermit, ApiError> {
        let busy = || ApiError::UploadsBusy { retry_after: self.retry_after };
        let bytes = declared.map_or(self.max_body, |n| usize::try_from(n).unwrap_or(usize::MAX).min(self.max_body));
        let count = self.count.clone().try_acquire_owned().map_err(|_| busy())?;
        let want = u32::try_from(kib(bytes)).map_err(|_| busy())?;
        let kib = self.kib.clone().try_acquire_many_owned(want).map_err(|_| busy())?;
        Ok(UploadPermit { _count: count, _kib: kib })
    }

    /// Uploads that may be read at once now.
    pub fn available(&self) -> usize {
        self.count.available_permits()
    }
}

/// The `Content-Length` a request declares.
pub fn declared_length(headers: &HeaderMap) -> Option<u64> {
    headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_objects_are_counted_outside_strings() {
        assert_eq!(count_json_objects(br#"{"a": [{}, {"b": "{{\"}"}], "c": "\\"}"#), 3);
        assert_eq!(count_json_objects(b"[{},{},{}"), 3, "truncated text still counts");
        let mut g = b"glTF\x02\0\0\0\0\0\0\0".to_vec();
        g.extend_from_slice(&6u32.to_le_bytes());
        g.extend_from_slice(b"JSON{{}}  ");
        g.extend_from_slice(b"BIN\0{{{{");
        assert_eq!(count_json_objects(gltf_json(&g)), 2, "only the JSON chunk of a GLB");
        assert_eq!(gltf_json(&g[..22]), b"{{", "a chunk cut short");
    }
}
