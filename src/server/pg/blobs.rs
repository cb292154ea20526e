//! Where a job's large values live: in their rows as `bytea` (the default), or, with
//! `--blob-store URL`, as objects in an object store (the `object_store` crate: `file://` for a
//! folder every node mounts; `s3://`, `gs://`, `az://` with the `cloud-blobs` build feature),
//! their rows naming the object instead.
//!
//! Which values: a running job's stored snapshot (values and default image), a finished job's
//! last snapshot and its results. Submissions stay in the database: one is written in the same
//! transaction that admits its job (capacity, idempotency key, row), and every claim reads it.
//!
//! Objects are written before the row that names them, so a row never names a missing object;
//! every write makes a new name (a time-ordered UUID), so an object is never overwritten while a
//! row may still name it. A job's objects share the prefix `jobs/{id}/`, deleted after the job's
//! rows; a node that dies between the two leaves that prefix behind (it holds no job's data any
//! row can reach).

use super::super::job::JobId;
use super::super::store::StoreError;
use axum::body::Bytes;
use futures_util::TryStreamExt;
use object_store::path::Path;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};
use std::sync::Arc;

/// A large value as its row holds it: the bytes, or the name of the object that holds them.
pub(super) struct Stored {
    pub inline: Option<Vec<u8>>,
    pub object: Option<String>,
}

/// Where large values go.
pub(super) enum Blobs {
    Database,
    Objects { store: Arc<dyn ObjectStore>, root: Path },
}

/// `key`'s object below `root`.
fn at(root: &Path, key: &str) -> Path {
    key.split('/').fold(root.clone(), |p, part| p.join(part))
}

fn blob_err(e: impl std::fmt::Display) -> StoreError {
    StoreError(format!("the blob store: {e}"))
}

impl Blobs {
    /// The store a `--blob-store` URL names (`None`: the database).
    pub fn open(url: Option<&str>) -> Result<Blobs, StoreError> {
        let Some(url) = url else { return Ok(Blobs::Database) };
        let parsed =
            url::Url::parse(url).map_err(|e| StoreError(format!("the blob store URL {url:?} is not valid: {e}")))?;
        let (store, root) = object_store::parse_url(&parsed)
            .map_err(|e| StoreError(format!("the blob store URL {url:?} cannot be used: {e}")))?;
        Ok(Blobs::Objects { store: Arc::from(store), root })
    }

    /// Keeps `bytes` as `name` of job `id`, under a name of its own (never overwritten).
    pub async fn put(&self, id: JobId, name: &str, bytes: Vec<u8>) -> Result<Stored, StoreError> {
        match self {
            Blobs::Database => Ok(Stored { inline: Some(bytes), object: None }),
            Blobs::Objects { store, root } => {
                let key = format!("jobs/{id}/{}-{name}", uuid::Uuid::now_v7().simple());
                let path = at(root, &key);
                store.put(&path, PutPayload::from(bytes)).await.map_err(blob_err)?;
                Ok(Stored { inline: None, object: Some(key) })
            }
        }
    }

    /// The bytes a row holds or names.
    pub async fn get(&self, inline: Option<Vec<u8>>, object: Option<String>) -> Result<Bytes, StoreError> {
        match (inline, object, self) {
            (Some(bytes), _, _) => Ok(Bytes::from(bytes)),
            (None, Some(key), Blobs::Objects { store, root }) => {
                let path = at(root, &key);
                let got = store.get(&path).await.map_err(blob_err)?;
                got.bytes().await.map_err(blob_err)
            }
            (None, Some(key), Blobs::Database) => {
                Err(StoreError(format!("a row names the object {key:?}, but this node has no --blob-store")))
            }
            (None, None, _) => Err(StoreError("a row holds neither bytes nor an object".into())),
        }
    }

    /// Deletes one object a row no longer names (a failure leaves it for the job's deletion).
    pub async fn forget(&self, object: Option<String>) {
        let (Some(key), Blobs::Objects { store, root }) = (object, self) else { return };
        if let Err(e) = store.delete(&at(root, &key)).await {
            tracing::warn!(error = %e, object = key, "cannot delete a replaced object");
        }
    }

    /// Deletes every object of job `id` (after its rows are gone).
    pub async fn delete_job(&self, id: JobId) {
        let Blobs::Objects { store, root } = self else { return };
        let prefix = at(root, &format!("jobs/{id}"));
        let listed: Result<Vec<_>, _> = store.list(Some(&prefix)).map_ok(|m| m.location).try_collect().await;
        let deleted = match listed {
            Ok(paths) => {
                let mut result = Ok(());
                for p in paths {
                    if let Err(e) = store.delete(&p).await {
                        result = Err(e);
                    }
                }
                result
            }
            Err(e) => Err(e),
        };
        if let Err(e) = deleted {
            tracing::warn!(job = %id, error = %e, "cannot delete the job's objects");
        }
    }
}
