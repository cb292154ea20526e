//! Resolving the URIs a glTF file uses for buffers and images — safely.
//!
//! `gltf::import` resolves `../` and `file://` against the real filesystem and panics on a malformed
//! percent escape (docs/references.md §7), so hemirad resolves URIs itself: `data:` URIs are decoded here,
//! every other URI must be a plain relative path (no scheme, no absolute path, no `..`, no empty or `.`
//! segment games) that a [`Resolve`] implementation maps to bytes. Nothing here ever touches the
//! network, and [`DirResolver`] never leaves its folder.

use base64::Engine as _;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Maps a validated relative path (already percent-decoded, `/`-separated) to its bytes.
pub trait Resolve {
    /// `limit` is the most bytes the caller will accept; implementations refuse larger files without
    /// reading them.
    fn fetch(&self, relative: &str, limit: u64) -> Result<Vec<u8>, String>;
}

/// Resolves nothing: for uploads and slices that must be self-contained.
pub struct NoExternal;

impl Resolve for NoExternal {
    fn fetch(&self, _relative: &str, _limit: u64) -> Result<Vec<u8>, String> {
        Err("external files are not available here; embed the data (GLB or data: URI)".to_owned())
    }
}

/// Resolves inside one folder (the folder of a `.gltf` on disk), refusing to follow anything out of it,
/// symbolic links included.
pub struct DirResolver {
    root: PathBuf,
}

impl DirResolver {
    pub fn new(root: &Path) -> std::io::Result<Self> {
        Ok(DirResolver { root: root.canonicalize()? })
    }
}

impl Resolve for DirResolver {
    fn fetch(&self, relative: &str, limit: u64) -> Result<Vec<u8>, String> {
        let path = self.root.join(relative);
        let real = path.canonicalize().map_err(|e| format!("cannot open {}: {e}", path.display()))?;
        if !real.starts_with(&self.root) {
            return Err(format!("{} lies outside the scene's folder", path.display()));
        }
        let meta = std::fs::metadata(&real).map_err(|e| format!("{}: {e}", real.display()))?;
        if !meta.is_file() {
            return Err(format!("{} is not a file", real.display()));
        }
        if meta.len() > limit {
            return Err(format!("{} is {} bytes, more than the limit of {limit}", real.display(), meta.len()));
        }
        std::fs::read(&real).map_err(|e| format!("cannot read {}: {e}", real.display()))
    }
}

/// Resolves against files supplied alongside the scene (a multipart upload), keyed by relative path.
#[derive(Default)]
pub struct MapResolver {
    files: HashMap<String, Vec<u8>>,
}

impl MapResolver {
    pub fn new() -> Self {
        MapResolver::default()
    }

    /// Adds a file under `name` (as the client named it; normalised like a URI would be).
    pub fn insert(&mut self, name: &str, bytes: Vec<u8>) -> Result<(), String> {
        let key = normalize_relative(name)?;
        self.files.insert(key, bytes);
        Ok(())
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.files.keys().map(String::as_str)
    }
}

impl Resolve for MapResolver {
    fn fetch(&self, relative: &str, limit: u64) -> Result<Vec<u8>, String> {
        let bytes = self.files.get(relative).ok_or_else(|| format!("no uploaded file is named {relative:?}"))?;
        if bytes.len() as u64 > limit {
            return Err(format!("{relative} is {} bytes, more than the limit of {limit}", bytes.len()));
        }
        Ok(bytes.clone())
    }
}

/// What a URI refers to after parsing.
pub(crate) enum Target {
    /// Decoded `data:` URI payload.
    Data(Vec<u8>),
    /// A safe relative path, percent-decoded, `/`-separated.
    Relative(String),
}

/// Parses a glTF URI (RFC 3986 reference as glTF uses them): a `data:` URI or a relative path.
pub(crate) fn parse(uri: &str, limit: u64) -> Result<Target, String> {
    if let Some(rest) = strip_prefix_ignore_case(uri, "data:") {
        return decode_data_uri(rest, limit).map(Target::Data);
    }
    if has_scheme(uri) {
        return Err("only data: URIs and relative paths are allowed (no schemes such as file: or http:)".to_owned());
    }
    normalize_relative(uri).map(Target::Relative)
}

fn strip_prefix_ignore_case<'a>(s: &'a str, prefix: &str) -> Option<&'a str> {
    if s.len() >= prefix.len() && s.is_char_boundary(prefix.len()) && s[..prefix.len()].eq_ignore_ascii_case(prefix) {
        Some(&s[prefix.len()..])
    } else {
        None
    }
}

/// RFC 3986 §3.1: `scheme ":"` where scheme = ALPHA *( ALPHA / DIGIT / "+" / "-" / "." ), before any
/// `/`, `?` or `#`.
fn has_scheme(uri: &str) -> bool {
    match uri.find(':') {
        None => false,
        Some(colon) => {
            let head = &uri[..colon];
            !head.is_empty()
                && !head.contains(['/', '?', '#'])
                && head.chars().next().is_some_and(|c| c.is_ascii_alphabetic())
        }
    }
}

/// Percent-decodes and validates a relative reference, returning a normalised `a/b/c` path.
fn normalize_relative(uri: &str) -> Result<String, String> {
    // Query and fragment do not name a file.
    let path_part = uri.split(['?', '#']).next().unwrap_or("");
    let decoded = percent_encoding::percent_decode_str(path_part)
        .decode_utf8()
        .map_err(|_| "the URI's percent escapes do not decode to UTF-8".to_owned())?;
    if decoded.is_empty() {
        return Err("the URI is empty".to_owned());
    }
    if decoded.contains('\0') || decoded.contains('\\') {
        return Err("the URI contains a NUL or backslash".to_owned());
    }
    if decoded.starts_with('/') || has_scheme(&decoded) {
        return Err("absolute paths are not allowed".to_owned());
    }
    let mut parts = Vec::new();
    for seg in decoded.split('/') {
        match seg {
            "" | "." => continue,
            ".." => return Err("`..` is not allowed: files must lie beside the scene".to_owned()),
            s => parts.push(s),
        }
    }
    if parts.is_empty() {
        return Err("the URI names no file".to_owned());
    }
    Ok(parts.join("/"))
}

/// Decodes the part of a `data:` URI after `data:`. Only the `;base64` form and plain percent-encoded
/// data are defined (RFC 2397).
fn decode_data_uri(rest: &str, limit: u64) -> Result<Vec<u8>, String> {
    let comma = rest.find(',').ok_or("the data: URI has no comma")?;
    let (meta, payload) = (&rest[..comma], &rest[comma + 1..]);
    let is_base64 = meta.split(';').any(|p| p.eq_ignore_ascii_case("base64"));
    // Base64 expands 3 bytes to 4 characters: refuse before decoding anything too big.
    let decoded_estimate = if is_base64 { payload.len() as u64 / 4 * 3 } else { payload.len() as u64 };
    if decoded_estimate > limit.saturating_add(3) {
        return Err(format!("the data: URI holds about {decoded_estimate} bytes, more than the limit of {limit}"));
    }
    if is_base64 {
        let trimmed: String = payload.chars().filter(|c| !c.is_ascii_whitespace()).collect();
        base64::engine::general_purpose::STANDARD
            .decode(trimmed.as_bytes())
            .or_else(|_| base64::engine::general_purpose::STANDARD_NO_PAD.decode(trimmed.as_bytes()))
            .map_err(|e| format!("the data: URI is not valid base64: {e}"))
    } else {
        Ok(percent_encoding::percent_decode_str(payload).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(uri: &str) -> Result<String, String> {
        match parse(uri, 1 << 20)? {
            Target::Relative(p) => Ok(p),
            Target::Data(_) => Err("data".into()),
        }
    }

    #[test]
    fn relative_paths_are_normalised() {
        assert_eq!(rel("a.bin").unwrap(), "a.bin");
        assert_eq!(rel("./sub//b.bin").unwrap(), "sub/b.bin");
        assert_eq!(rel("Box%20With%20Spaces.bin").unwrap(), "Box With Spaces.bin");
        assert_eq!(rel("tex.png?x=1#frag").unwrap(), "tex.png");
    }

    #[test]
    fn escapes_from_the_folder_are_refused() {
        for bad in [
            "../secret.bin",
            "a/../../b",
            "%2e%2e/x",
            "/etc/passwd",
            "%2Fetc%2Fpasswd",
            "file:///etc/passwd",
            "FILE:/etc/passwd",
            "http://example.com/x.bin",
            "C:/Windows/x",
            "a\\..\\b",
            "%FF.bin",
            "",
            "x%00y",
        ] {
            assert!(rel(bad).is_err(), "{bad:?} must be refused");
        }
    }

    #[test]
    fn data_uris_decode() {
        match parse("data:application/octet-stream;base64,AAECAw==", 100).unwrap() {
            Target::Data(d) => assert_eq!(d, vec![0, 1, 2, 3]),
            Target::Relative(_) => panic!("not data"),
        }
        match parse("data:,a%20b", 100).unwrap() {
            Target::Data(d) => assert_eq!(d, b"a b"),
            Target::Relative(_) => panic!("not data"),
        }
        assert!(parse("data:application/octet-stream;base64,!!!", 100).is_err());
        assert!(parse("data:;base64", 100).is_err());
        let big = format!("data:;base64,{}", "A".repeat(4000));
        assert!(parse(&big, 100).is_err(), "size limit before decoding");
    }

    #[test]
    fn dir_resolver_stays_inside() {
        let outer = tempfile::tempdir().unwrap();
        let inner = outer.path().join("scene");
        std::fs::create_dir(&inner).unwrap();
        std::fs::write(outer.path().join("secret.bin"), b"secret").unwrap();
        std::fs::write(inner.join("ok.bin"), b"ok").unwrap();
        #[cfg(unix)]
        std::os::unix::fs::symlink(outer.path().join("secret.bin"), inner.join("link.bin")).unwrap();
        let r = DirResolver::new(&inner).unwrap();
        assert_eq!(r.fetch("ok.bin", 10).unwrap(), b"ok");
        assert!(r.fetch("ok.bin", 1).is_err(), "size limit");
        #[cfg(unix)]
        assert!(r.fetch("link.bin", 10).unwrap_err().contains("outside"));
        assert!(r.fetch("missing.bin", 10).is_err());
    }
}
