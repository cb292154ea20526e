//! The web page behind `GET /`: its HTML, CSS and JavaScript (`web/`) and the parts of three.js it
//! loads (`web/vendor/three/`, pinned and checked by `web/vendor/sync.sh`), compiled into the binary
//! so that the page needs nothing but this server.
//!
//! The page is a client of the public API like any other: it builds its settings form from
//! `GET /v1/settings`, submits with `POST /v1/jobs`, follows `/v1/jobs/{id}/events` and shows the
//! output routes. This module only holds the files: [`ASSETS`] is the one list of them (the router
//! serves each, `api/openapi.yaml` documents each, and a test checks both and that every file under
//! `web/` is in it), with a media type from the name, a strong ETag from the bytes and, for the
//! HTML, a Content-Security-Policy that lets the browser load and connect to this origin only.

use base64::Engine as _;
use sha2::{Digest, Sha256};
use std::sync::LazyLock;

/// One file of the page.
#[derive(Debug)]
pub struct Asset {
    /// Where it is served.
    pub route: &'static str,
    /// Where it is in the repository.
    pub file: &'static str,
    pub bytes: &'static [u8],
}

macro_rules! asset {
    ($route:literal, $file:literal) => {
        Asset { route: $route, file: $file, bytes: include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/", $file)) }
    };
}

/// Every file of the page. Files under `web/` are served under `/ui/` by the same relative path,
/// so the ES modules' relative imports (`../utils/BufferGeometryUtils.js`) resolve as they do in
/// the npm package; the page itself is `/`.
pub static ASSETS: &[Asset] = &[
    asset!("/", "web/index.html"),
    asset!("/ui/app.css", "web/app.css"),
    asset!("/ui/app.js", "web/app.js"),
    asset!("/ui/view3d.js", "web/view3d.js"),
    Asset { route: "/ui/cornell.gltf", file: "scenes/cornell.gltf", bytes: crate::DEFAULT_SCENE },
    asset!("/ui/vendor/three/LICENSE", "web/vendor/three/LICENSE"),
    asset!("/ui/vendor/three/build/three.core.js", "web/vendor/three/build/three.core.js"),
    asset!("/ui/vendor/three/build/three.module.js", "web/vendor/three/build/three.module.js"),
    asset!(
        "/ui/vendor/three/examples/jsm/controls/OrbitControls.js",
        "web/vendor/three/examples/jsm/controls/OrbitControls.js"
    ),
    asset!(
        "/ui/vendor/three/examples/jsm/loaders/GLTFLoader.js",
        "web/vendor/three/examples/jsm/loaders/GLTFLoader.js"
    ),
    asset!(
        "/ui/vendor/three/examples/jsm/utils/BufferGeometryUtils.js",
        "web/vendor/three/examples/jsm/utils/BufferGeometryUtils.js"
    ),
    asset!(
        "/ui/vendor/three/examples/jsm/utils/SkeletonUtils.js",
        "web/vendor/three/examples/jsm/utils/SkeletonUtils.js"
    ),
];

/// The media type of a served file, from its name (RFC 9239 for JavaScript, RFC 9110's `text/*`
/// default of US-ASCII made UTF-8 explicit).
pub fn media_type(route: &str) -> &'static str {
    if route.ends_with('/') {
        return "text/html; charset=utf-8";
    }
    let name = route.rsplit('/').next().unwrap_or("");
    match name.rsplit_once('.').map(|(_, ext)| ext) {
        Some("html") => "text/html; charset=utf-8",
        Some("css") => "text/css; charset=utf-8",
        Some("js") => "text/javascript; charset=utf-8",
        Some("gltf") => crate::server::upload::GLTF,
        Some("glb") => crate::server::upload::GLB,
        _ => "text/plain; charset=utf-8",
    }
}

/// Strong ETags, one per asset in [`ASSETS`]' order: the first 128 bits of the SHA-256 of the bytes,
/// so a new binary with the same file answers `304` to a browser that has it.
static TAGS: LazyLock<Vec<String>> =
    LazyLock::new(|| ASSETS.iter().map(|a| format!("\"{}\"", hex::encode(&Sha256::digest(a.bytes)[..16]))).collect());

/// Each asset gzip-encoded (RFC 1952), in [`ASSETS`]' order, made once on first use: the page is
/// mostly three.js's source, which gzip shrinks several-fold for a phone's connection.
static GZIPPED: LazyLock<Vec<Vec<u8>>> = LazyLock::new(|| ASSETS.iter().map(|a| gzip(a.bytes)).collect());

/// Strong ETags of the gzip representations: a representation's tag names its bytes (RFC 9110
/// §8.8.3), so the encoded one has its own, the identity tag with `-gzip` inside the quotes.
static GZIP_TAGS: LazyLock<Vec<String>> =
    LazyLock::new(|| TAGS.iter().map(|t| format!("{}-gzip\"", t.trim_end_matches('"'))).collect());

fn gzip(bytes: &[u8]) -> Vec<u8> {
    use std::io::Write as _;
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    // Writing to a Vec cannot fail; were it to, the empty result serves the identity bytes.
    e.write_all(bytes).and_then(|()| e.finish()).unwrap_or_default()
}

/// Whether an `Accept-Encoding` header value (RFC 9110 §12.5.3) accepts gzip: `gzip`, `x-gzip`
/// or `*` listed with a non-zero quality, and gzip not refused by name.
pub fn accepts_gzip(accept_encoding: &str) -> bool {
    let mut named = None;
    let mut any = false;
    for item in accept_encoding.split(',') {
        let mut parts = item.split(';').map(str::trim);
        let coding = parts.next().unwrap_or("").to_ascii_lowercase();
        let q = parts
            .filter_map(|p| p.strip_prefix("q=").or_else(|| p.strip_prefix("Q=")))
            .find_map(|v| v.trim().parse::<f64>().ok())
            .unwrap_or(1.0);
        match coding.as_str() {
            "gzip" | "x-gzip" => named = Some(named.unwrap_or(false) || q > 0.0),
            "*" => any = q > 0.0,
            _ => {}
        }
    }
    named.unwrap_or(any)
}

/// One representation of an asset: its bytes, their tag, and whether they are gzip-encoded.
pub struct Representation {
    pub bytes: &'static [u8],
    pub etag: &'static str,
    pub gzip: bool,
}

impl Asset {
    fn index(&self) -> Option<usize> {
        ASSETS.iter().position(|a| a.route == self.route)
    }

    pub fn etag(&self) -> &'static str {
        self.index().and_then(|i| TAGS.get(i)).map_or("\"\"", String::as_str)
    }

    pub fn media_type(&self) -> &'static str {
        media_type(self.route)
    }

    /// The gzip-encoded representation where the client accepts it (and it is smaller), else
    /// the bytes as they are.
    pub fn representation(&'static self, accept_encoding: Option<&str>) -> Representation {
        let identity = Representation { bytes: self.bytes, etag: self.etag(), gzip: false };
        if !accept_encoding.is_some_and(accepts_gzip) {
            return identity;
        }
        let encoded = self.index().and_then(|i| Some((GZIPPED.get(i)?, GZIP_TAGS.get(i)?)));
        match encoded {
            Some((bytes, etag)) if !bytes.is_empty() && bytes.len() < self.bytes.len() => {
                Representation { bytes, etag, gzip: true }
            }
            _ => identity,
        }
    }
}

/// The page's policy: everything from this origin only, images also from the `blob:` URLs the
/// page makes of downloaded snapshots (and the glTF loader of embedded textures), and the one
/// inline script, the import map, allowed by its hash. A request anywhere else is refused by the
/// browser (and reported on its console, which the browser test reads).
pub static CONTENT_SECURITY_POLICY: LazyLock<String> = LazyLock::new(|| {
    let page = ASSETS.first().map_or("", |a| std::str::from_utf8(a.bytes).unwrap_or(""));
    let scripts: String = inline_scripts(page)
        .map(|s| format!(" 'sha256-{}'", base64::engine::general_purpose::STANDARD.encode(Sha256::digest(s))))
        .collect();
    format!(
        "default-src 'self'; script-src 'self'{scripts}; style-src 'self'; img-src 'self' blob: data:; \
         connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
    )
});

/// The contents of the page's inline `<script>` elements (those without `src`), as the browser
/// hashes them for `script-src`.
fn inline_scripts(page: &str) -> impl Iterator<Item = &str> {
    page.split("<script").skip(1).filter_map(|rest| {
        let (attrs, body) = rest.split_once('>')?;
        let (body, _) = body.split_once("</script>")?;
        (!attrs.contains("src=")).then_some(body)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn media_types_follow_the_name() {
        assert_eq!(media_type("/"), "text/html; charset=utf-8");
        assert_eq!(media_type("/ui/app.js"), "text/javascript; charset=utf-8");
        assert_eq!(media_type("/ui/app.css"), "text/css; charset=utf-8");
        assert_eq!(media_type("/ui/cornell.gltf"), "model/gltf+json");
        assert_eq!(media_type("/ui/vendor/three/LICENSE"), "text/plain; charset=utf-8");
    }

    #[test]
    fn gzip_is_accepted_as_the_header_says() {
        for yes in ["gzip", "deflate, gzip;q=0.5", "br, x-gzip", "*", "GZIP", "gzip ; q=1.0", "*;q=0.1"] {
            assert!(accepts_gzip(yes), "{yes}");
        }
        for no in ["", "identity", "br, deflate", "gzip;q=0", "*, gzip;q=0", "gzip; q=0.000", "*;q=0"] {
            assert!(!accepts_gzip(no), "{no}");
        }
    }

    #[test]
    fn the_gzip_representation_decodes_to_the_file_and_has_its_own_tag() {
        use std::io::Read as _;
        let script = ASSETS.iter().find(|a| a.route.ends_with("three.core.js")).unwrap();
        let r = script.representation(Some("gzip, br"));
        assert!(r.gzip && r.bytes.len() < script.bytes.len() / 3);
        assert_ne!(r.etag, script.etag());
        let mut decoded = Vec::new();
        flate2::read::GzDecoder::new(r.bytes).read_to_end(&mut decoded).unwrap();
        assert!(decoded == script.bytes);
        let plain = script.representation(Some("br"));
        assert!(!plain.gzip && plain.bytes == script.bytes && plain.etag == script.etag());
        assert!(!script.representation(None).gzip);
    }

    #[test]
    fn every_asset_has_its_own_tag_and_the_import_map_is_hashed() {
        let tags: std::collections::HashSet<&str> = ASSETS.iter().map(Asset::etag).collect();
        assert_eq!(tags.len(), ASSETS.len());
        let page = std::str::from_utf8(ASSETS[0].bytes).unwrap();
        assert_eq!(ASSETS[0].route, "/");
        let inline: Vec<&str> = inline_scripts(page).collect();
        assert_eq!(inline.len(), 1, "the page has one inline script, its import map");
        assert!(inline[0].contains("\"three\""));
        assert_eq!(CONTENT_SECURITY_POLICY.matches("'sha256-").count(), 1);
        let tagged = "<p><script type=\"importmap\">{}</script><script type=\"module\" src=\"/a.js\"></script>";
        assert_eq!(inline_scripts(tagged).collect::<Vec<_>>(), ["{}"]);
    }
}
