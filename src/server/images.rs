//! A job's snapshots in every output format (images, reports), made on request off the async
//! runtime.
//!
//! Rendering and encoding run in `spawn_blocking` and inside a rayon pool of their own, so they
//! neither block the event loop nor take threads from the solves; a semaphore bounds how many run
//! at once. Encoded outputs are cached by their ETag (job, snapshot version, format, and the view
//! where the format depends on it), so polling a running job re-renders only when a new snapshot
//! exists, and never for a `304`.

use super::config::Config;
use super::error::ApiError;
use super::job::{JobRecord, Results, Snapshot};
use super::wire::ImageQuery;
use crate::output::{self, Display, Exposure, Format, Frame};
use crate::pipeline::{Prepared, Timings};
use crate::report::ReportInput;
use crate::solver::StopReason;
use axum::body::Bytes;
use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use tokio::sync::Semaphore;

/// One representation of a snapshot: a format and the view it is made with, resolved against the
/// job's settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Variant {
    pub format: Format,
    pub view: output::View,
}

impl Variant {
    /// Resolves a request: a missing size follows the job's image (keeping its aspect ratio when
    /// only one side is given, up to the image limit: [`crate::settings::image_size`]); exposure
    /// and tone curve default to the job's.
    pub fn resolve(format: Format, q: &ImageQuery, job: &JobRecord, config: &Config) -> Result<Variant, ApiError> {
        let (w0, h0) = (job.scene.width.max(1), job.scene.height.max(1));
        let aspect = w0 as f64 / h0 as f64;
        let caps = &config.caps;
        let (width, height) = crate::settings::image_size(q.width, q.height, aspect, caps).unwrap_or((w0, h0));
        if width == 0 || height == 0 || width > caps.max_width || height > caps.max_height {
            return Err(ApiError::Unprocessable(format!(
                "image {width}×{height} is outside the limits 1..={}×1..={}",
                caps.max_width, caps.max_height
            )));
        }
        let exposure = q.exposure.unwrap_or(job.settings.exposure);
        if let Exposure::Ev(ev) = exposure {
            if !(ev.is_finite() && ev.abs() <= 64.0) {
                return Err(ApiError::Unprocessable(format!("exposure {ev} must be `auto` or stops in -64..=64")));
            }
        }
        let tonemap = q.tonemap.unwrap_or(job.settings.tonemap);
        Ok(Variant { format, view: output::View { width, height, display: Display { exposure, tonemap } } })
    }

    /// What a plain request (no query) gets: what a finished job keeps as its result.
    pub fn default_for(format: Format, job: &JobRecord, config: &Config) -> Result<Variant, ApiError> {
        Variant::resolve(format, &ImageQuery::default(), job, config)
    }

    /// A strong validator for this variant of snapshot `version` of `job` (of its current attempt:
    /// a job started over after a restart numbers its snapshots from 1 again). It names what the
    /// bytes depend on, as the format's registry entry says.
    pub fn etag(&self, job: &JobRecord, version: u64) -> String {
        let spec = self.format.spec();
        let mut tag = format!("\"{}-s{version}-{}", snapshot_tag(job), self.format.extension());
        if spec.sized {
            tag.push_str(&format!("-{}x{}", self.view.width, self.view.height));
        }
        if spec.displayed {
            match self.view.display.exposure {
                Exposure::Auto => tag.push_str("-auto"),
                Exposure::Ev(ev) => tag.push_str(&format!("-ev{ev}")),
            }
            tag.push_str(&format!("-{}", self.view.display.tonemap.as_str()));
        }
        tag.push('"');
        tag
    }
}

/// The part of a validator that names a job's attempt: its id, and the attempt once it was started
/// over.
pub fn snapshot_tag(job: &JobRecord) -> String {
    if job.attempt == 0 {
        job.id.to_string()
    } else {
        format!("{}-a{}", job.id, job.attempt)
    }
}

/// The solved state a snapshot of `model` stands for, seen through `view`.
fn solved<'a>(model: &'a Prepared, snap: &'a Snapshot, view: output::View) -> Frame<'a> {
    let state = ReportInput {
        prepared: model,
        model: &snap.model,
        radiosity: &snap.radiosity,
        progress: snap.progress,
        // `finished` below tells the report whether this is the solve's end.
        stop: snap.stop.unwrap_or(StopReason::Cancelled),
        energy: snap.energy,
        ambient: snap.ambient,
        max_row_sum: snap.max_row_sum,
        timings: Timings { solve: snap.progress.elapsed.as_secs_f64(), ..model.timings },
    };
    Frame::new(state, snap.stop.is_some(), &snap.display, view)
}

/// Encoded outputs by ETag, bounded in bytes; the oldest entry goes first.
struct Cache {
    limit: usize,
    bytes: usize,
    order: VecDeque<String>,
    images: HashMap<String, Bytes>,
}

impl Cache {
    fn get(&self, tag: &str) -> Option<Bytes> {
        self.images.get(tag).cloned()
    }

    fn put(&mut self, tag: String, image: Bytes) {
        if image.len() > self.limit || self.images.contains_key(&tag) {
            return;
        }
        while self.bytes + image.len() > self.limit {
            let Some(old) = self.order.pop_front() else { break };
            if let Some(b) = self.images.remove(&old) {
                self.bytes -= b.len();
            }
        }
        self.bytes += image.len();
        self.order.push_back(tag.clone());
        self.images.insert(tag, image);
    }
}

pub struct Renderer {
    pool: Arc<rayon::ThreadPool>,
    permits: Arc<Semaphore>,
    cache: Mutex<Cache>,
}

impl Renderer {
    pub fn new(config: &Config) -> Result<Renderer, String> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(config.render_threads)
            .thread_name(|i| format!("hemirad-render-{i}"))
            .build()
            .map_err(|e| format!("cannot start the render threads: {e}"))?;
        Ok(Renderer {
            pool: Arc::new(pool),
            permits: Arc::new(Semaphore::new(config.render_threads)),
            cache: Mutex::new(Cache {
                limit: config.image_cache_bytes,
                bytes: 0,
                order: VecDeque::new(),
                images: HashMap::new(),
            }),
        })
    }

    fn cache(&self) -> std::sync::MutexGuard<'_, Cache> {
        self.cache.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Runs `work` on the render pool from a blocking thread, at most `render_threads` at once.
    /// The permit travels with the work: a client that hangs up cannot free its slot while its
    /// render (which cannot be stopped) still runs.
    async fn offload<T: Send + 'static>(&self, work: impl FnOnce() -> T + Send + 'static) -> Result<T, ApiError> {
        let permit = self
            .permits
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| ApiError::Internal("render permits closed".into()))?;
        let pool = self.pool.clone();
        tokio::task::spawn_blocking(move || {
            let out = pool.install(work);
            drop(permit);
            out
        })
        .await
        .map_err(|e| ApiError::Internal(format!("a render task failed: {e}")))
    }

    /// The output cached under `tag`, if any.
    pub fn cached(&self, tag: &str) -> Option<Bytes> {
        self.cache().get(tag)
    }

    /// The encoded `variant` of `snap`, from the cache or freshly made.
    pub async fn output(
        &self,
        tag: &str,
        model: Arc<Prepared>,
        snap: Arc<Snapshot>,
        variant: Variant,
    ) -> Result<Bytes, ApiError> {
        if let Some(b) = self.cache().get(tag) {
            return Ok(b);
        }
        let encoded = self
            .offload(move || variant.format.encode(&solved(&model, &snap, variant.view)))
            .await?
            .map_err(|e| ApiError::Internal(e.to_string()))?;
        let bytes = Bytes::from(encoded);
        self.cache().put(tag.to_owned(), bytes.clone());
        Ok(bytes)
    }

    /// A finished job's results: the default variant of its last snapshot in every format (the
    /// picture rendered once for all of them), cached as downloads would be.
    pub async fn results(
        &self,
        job: &JobRecord,
        model: Arc<Prepared>,
        snap: Arc<Snapshot>,
        config: &Config,
    ) -> Result<Results, ApiError> {
        let variants =
            Format::ALL.iter().map(|&f| Variant::default_for(f, job, config)).collect::<Result<Vec<_>, _>>()?;
        let tags: Vec<String> = variants.iter().map(|v| v.etag(job, snap.version)).collect();
        let s = snap.clone();
        let files = self
            .offload(move || {
                let view = variants.first().map(|v| v.view);
                let mut files = Vec::new();
                if let Some(view) = view {
                    let solved = solved(&model, &s, view);
                    for v in &variants {
                        // Every default variant has the job's size and display transform.
                        debug_assert_eq!(v.view, view);
                        files.push((v.format, Bytes::from(v.format.encode(&solved)?)));
                    }
                }
                Ok::<_, output::OutputError>(files)
            })
            .await?
            .map_err(|e| ApiError::Internal(e.to_string()))?;
        let mut cache = self.cache();
        for (tag, (_, bytes)) in tags.into_iter().zip(&files) {
            cache.put(tag, bytes.clone());
        }
        drop(cache);
        Ok(Results { snapshot: snap, files })
    }
}
