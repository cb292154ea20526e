use thiserror::Error;

/// Why a scene could not be read. Every variant names the file or glTF object at fault.
#[derive(Debug, Error)]
pub enum SceneError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// The bytes are not glTF: bad GLB framing, malformed JSON, wrong magic.
    #[error("{file}: not a valid glTF 2.0 file: {reason}")]
    Parse { file: String, reason: String },
    /// The JSON parsed but breaks the glTF schema (paths as the gltf crate reports them).
    #[error("{file}: glTF validation failed: {}", .errors.join("; "))]
    Validation { file: String, errors: Vec<String> },
    #[error("{file}: buffer {buffer}: {reason}")]
    Buffer { file: String, buffer: String, reason: String },
    #[error("{file}: {what} {uri:?}: {reason}")]
    Uri { file: String, what: String, uri: String, reason: String },
    #[error("{file}: {location}, accessor {accessor}: {reason}")]
    Accessor { file: String, location: String, accessor: String, reason: String },
    #[error("{file}: {location}: {reason}")]
    Primitive { file: String, location: String, reason: String },
    #[error("{file}: node {node}: {reason}")]
    Node { file: String, node: String, reason: String },
    #[error("{file}: {reason}")]
    Unsupported { file: String, reason: String },
    /// A configured limit was hit before anything big was allocated.
    #[error("{file}: {what} is {actual}, more than the limit of {limit}")]
    TooLarge { file: String, what: String, actual: u64, limit: u64 },
    #[error("there is no camera {index}: the scene has {count}")]
    NoSuchCamera { index: usize, count: usize },
    #[error("{0}")]
    Invalid(String),
    /// The caller cancelled the import (a client hung up, the server is shutting down).
    #[error("{file}: the import was cancelled")]
    Cancelled { file: String },
    /// The glTF library panicked on this input; the panic was contained.
    #[error("{file}: the glTF reader failed on this input: {reason}")]
    ReaderPanic { file: String, reason: String },
}
