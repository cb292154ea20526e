//! The web page as the server serves it: every file with its media type, ETag and `304`; every file
//! under `web/` served and every module import resolving to a served file (so nothing the page loads
//! is missing or comes from elsewhere); and the settings schema the page builds its form from,
//! against the declaration, the server's configured limits and `api/openapi.yaml`. The page's
//! behaviour in a browser is `tests/browser/`'s.

use crate::server::{conforms, get, get_with, openapi, test_config, Service, TestServer};
use hemirad::server::routes::routes;
use hemirad::server::web::{Asset, ASSETS};
use hemirad::settings::Settings;
use serde_json::Value;
use std::path::Path;
use std::time::Duration;

fn repo(path: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

fn asset(route: &str) -> &'static Asset {
    ASSETS.iter().find(|a| a.route == route).unwrap_or_else(|| panic!("no asset {route}"))
}

#[test]
fn the_page_and_its_files_are_served_with_their_types_and_tags() {
    let s = TestServer::start(test_config());
    for a in ASSETS {
        let r = get(&s.url(a.route));
        assert_eq!(r.status, 200, "{}", a.route);
        assert_eq!(r.header("content-type").as_deref(), Some(a.media_type()), "{}", a.route);
        assert!(r.body == std::fs::read(repo(a.file)).unwrap(), "{} is not the bytes of {}", a.route, a.file);
        assert_eq!(r.header("cache-control").as_deref(), Some("no-cache"));
        let tag = r.header("etag").unwrap_or_else(|| panic!("{} has no ETag", a.route));
        let again = get_with(&s.url(a.route), "If-None-Match", &tag);
        assert_eq!(again.status, 304, "{}", a.route);
        assert!(again.body.is_empty());
    }
    // gzip where the browser accepts it: the same bytes once decoded, under a tag of their own,
    // and 304 for that tag.
    let mut plain_total = 0;
    let mut gzip_total = 0;
    for a in ASSETS {
        let r = get_with(&s.url(a.route), "Accept-Encoding", "gzip, deflate, br");
        assert_eq!(r.status, 200, "{}", a.route);
        assert_eq!(r.header("vary").as_deref(), Some("accept-encoding"), "{}", a.route);
        let tag = r.header("etag").unwrap();
        let decoded = if r.header("content-encoding").as_deref() == Some("gzip") {
            assert_ne!(tag, a.etag(), "{}: the gzip bytes need a tag of their own", a.route);
            let mut out = Vec::new();
            std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(&r.body[..]), &mut out).unwrap();
            out
        } else {
            r.body.clone()
        };
        assert!(decoded == a.bytes, "{} decodes to other bytes", a.route);
        plain_total += a.bytes.len();
        gzip_total += r.body.len();
        let again = get_with(&s.url(a.route), "If-None-Match", &tag);
        // Without Accept-Encoding the gzip tag is not the current representation's.
        assert_eq!(again.status, if tag == a.etag() { 304 } else { 200 }, "{}", a.route);
    }
    assert!(gzip_total * 3 < plain_total, "gzip: {gzip_total} of {plain_total} bytes");

    let page = get(&s.url("/"));
    let csp = page.header("content-security-policy").expect("the page has a security policy");
    assert!(csp.starts_with("default-src 'self';"), "{csp}");
    assert!(csp.contains("connect-src 'self'"), "{csp}");
    assert!(String::from_utf8_lossy(&page.body).contains("id=\"file-input\""));
    // Media types the document names are the ones served.
    let doc = openapi();
    for a in ASSETS {
        let op = &doc["paths"][a.route]["get"];
        let r = op["responses"]["200"]["$ref"].as_str().unwrap_or_else(|| panic!("{} is not documented", a.route));
        let name = r.rsplit('/').next().unwrap();
        let content = doc["components"]["responses"][name]["content"].as_object().unwrap();
        let essence = a.media_type().split(';').next().unwrap();
        assert!(content.contains_key(essence), "{}: documented {content:?}, served {essence}", a.route);
    }
}

/// Module specifiers imported by a script: `import … from '…'`, `export … from '…'` and
/// `import '…'` statements, not examples in comments.
fn imports(source: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in source.lines().map(str::trim_start) {
        let statement = line.starts_with("import ") || line.starts_with("export ") || line.starts_with('}');
        if !statement {
            continue;
        }
        let spec = line.split_once(" from ").map(|(_, r)| r).or_else(|| line.strip_prefix("import "));
        if let Some(rest) = spec.map(str::trim_start) {
            let quote = rest.chars().next();
            if let Some(q @ ('\'' | '"')) = quote {
                if let Some(end) = rest[1..].find(q) {
                    out.push(rest[1..1 + end].to_owned());
                }
            }
        }
    }
    out
}

/// The page's import map: bare specifier (or prefix) → URL.
fn import_map(page: &str) -> Vec<(String, String)> {
    let start = page.find("<script type=\"importmap\">").expect("an import map") + "<script type=\"importmap\">".len();
    let end = start + page[start..].find("</script>").unwrap();
    let map: Value = serde_json::from_str(&page[start..end]).expect("the import map is JSON");
    map["imports"].as_object().unwrap().iter().map(|(k, v)| (k.clone(), v.as_str().unwrap().to_owned())).collect()
}

/// Where the browser loads `spec` from, imported by the module at `base`.
fn resolve(spec: &str, base: &str, map: &[(String, String)]) -> String {
    if spec.starts_with('/') {
        return spec.to_owned();
    }
    if spec.starts_with("./") || spec.starts_with("../") {
        let mut parts: Vec<&str> = base.split('/').collect();
        parts.pop();
        for seg in spec.split('/') {
            match seg {
                "." => {}
                ".." => {
                    parts.pop();
                }
                s => parts.push(s),
            }
        }
        return parts.join("/");
    }
    for (key, url) in map {
        if key == spec {
            return url.clone();
        }
        if let Some(rest) = key.ends_with('/').then(|| spec.strip_prefix(key.as_str())).flatten() {
            return format!("{url}{rest}");
        }
    }
    panic!("{base} imports {spec:?}, which the import map does not name")
}

#[test]
fn every_file_under_web_is_served_and_everything_the_page_loads_is_a_served_file() {
    // Files under web/ that are not the page's: the vendoring's pin, script and notes.
    let not_served =
        ["web/vendor/package.json", "web/vendor/package-lock.json", "web/vendor/sync.sh", "web/vendor/README.md"];
    let mut on_disk = Vec::new();
    let mut stack = vec![repo("web")];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let rel = path.strip_prefix(env!("CARGO_MANIFEST_DIR")).unwrap().to_string_lossy().replace('\\', "/");
                if !not_served.contains(&rel.as_str()) {
                    on_disk.push(rel);
                }
            }
        }
    }
    for file in &on_disk {
        assert!(ASSETS.iter().any(|a| a.file == file), "{file} is under web/ but not served (src/server/web.rs)");
    }
    let served: Vec<String> = routes().into_iter().filter(|(m, _)| *m == "GET").map(|(_, p)| p).collect();
    let is_served = |url: &str| served.iter().any(|p| p == url);

    let page = std::str::from_utf8(asset("/").bytes).unwrap();
    let map = import_map(page);
    for (_, url) in &map {
        let probe = if url.ends_with('/') { format!("{url}loaders/GLTFLoader.js") } else { url.clone() };
        assert!(is_served(&probe), "the import map names {url}, which is not served");
    }
    // Every src= and href= of the page is this server's (or a data: URI).
    for attr in ["src=\"", "href=\""] {
        for piece in page.split(attr).skip(1) {
            let url = &piece[..piece.find('"').unwrap()];
            assert!(url.starts_with("data:") || is_served(url), "the page loads {url}, which is not served");
        }
    }
    // Every import of every module, followed from the page's scripts.
    let mut todo: Vec<String> = vec!["/ui/app.js".into()];
    let mut seen = Vec::new();
    while let Some(route) = todo.pop() {
        if seen.contains(&route) {
            continue;
        }
        let source = std::str::from_utf8(asset(&route).bytes).unwrap();
        for spec in imports(source) {
            let url = resolve(&spec, &route, &map);
            assert!(is_served(&url), "{route} imports {spec} = {url}, which is not served");
            todo.push(url);
        }
        seen.push(route);
    }
    for needed in [
        "/ui/view3d.js",
        "/ui/vendor/three/build/three.core.js",
        "/ui/vendor/three/examples/jsm/utils/BufferGeometryUtils.js",
    ] {
        assert!(seen.iter().any(|s| s == needed), "{needed} is not reached from the page: {seen:?}");
    }
    // The page's own files name no other origin.
    for route in ["/", "/ui/app.js", "/ui/view3d.js", "/ui/app.css"] {
        let text = std::str::from_utf8(asset(route).bytes).unwrap();
        assert!(!text.contains("http://") && !text.contains("https://"), "{route} names another origin");
    }
}

#[test]
fn module_imports_are_found_and_resolved_as_a_browser_does() {
    let js = "import { a } from './a.js';\n// import { no } from 'comment';\n * from 'doc';\nimport {\n  b,\n} from \"three\";\nimport '../side.js';\nexport { c } from './c.js';";
    assert_eq!(imports(js), ["./a.js", "three", "../side.js", "./c.js"]);
    let map = vec![("three".to_owned(), "/t/three.js".to_owned()), ("three/addons/".to_owned(), "/t/jsm/".to_owned())];
    assert_eq!(resolve("../utils/U.js", "/t/jsm/loaders/L.js", &map), "/t/jsm/utils/U.js");
    assert_eq!(resolve("./x.js", "/t/a.js", &map), "/t/x.js");
    assert_eq!(resolve("three", "/app.js", &map), "/t/three.js");
    assert_eq!(resolve("three/addons/controls/O.js", "/app.js", &map), "/t/jsm/controls/O.js");
}

fn schema_of(s: &TestServer) -> Value {
    let r = get(&s.url("/v1/settings"));
    assert_eq!(r.status, 200);
    assert_eq!(r.header("content-type").as_deref(), Some("application/json"));
    let v = r.json();
    conforms("SettingsSchema", &v);
    v
}

#[test]
fn the_settings_schema_is_the_declaration_under_this_servers_limits() {
    let mut config = test_config();
    config.caps.max_elements = 12_345;
    config.caps.max_width = 640;
    config.max_solve_time = Duration::from_secs(77);
    let s = TestServer::start(config);
    let v = schema_of(&s);
    let props = v["properties"].as_object().unwrap();
    // In declaration order, as the serialised text lists them.
    let text = get(&s.url("/v1/settings")).body;
    let text = String::from_utf8(text).unwrap();
    let names: Vec<String> = Settings::describe(&Default::default()).into_iter().map(|d| d.name).collect();
    let positions: Vec<usize> = names.iter().map(|n| text.find(&format!("\"{n}\":{{")).unwrap()).collect();
    assert!(positions.windows(2).all(|w| w[0] < w[1]), "properties out of declaration order");
    assert_eq!(props.len(), names.len());
    assert_eq!(props["elements"]["maximum"], 12_345);
    assert_eq!(props["width"]["maximum"], 640);
    assert_eq!(props["time_limit"]["maximum"], 77.0);
    assert_eq!(props["time_limit"]["default"], 77.0);
    assert_eq!(props["adaptive"]["type"], "boolean");

    // Under the default limits it is the document's SettingsInput (where the document states a
    // server limit, time_limit's maximum and default, it is the configured one).
    let s = TestServer::start(test_config());
    let served = schema_of(&s);
    let doc = openapi();
    let documented = doc["components"]["schemas"]["SettingsInput"]["properties"].as_object().unwrap();
    for (name, p) in served["properties"].as_object().unwrap() {
        let d = &documented[name];
        if let Some(t) = d["type"].as_str() {
            assert_eq!(p["type"], t, "type of {name}");
        }
        for key in ["enum", "default", "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"] {
            if name == "time_limit" && (key == "maximum" || key == "exclusiveMaximum" || key == "default") {
                continue;
            }
            let (a, b) = (&p[key], &d[key]);
            let same = a == b || a.as_f64().is_some_and(|x| b.as_f64() == Some(x));
            assert!(same, "{key} of {name}: served {a}, documented {b}");
        }
        assert!(p["description"].as_str().is_some_and(|t| !t.is_empty()), "{name}");
    }
    assert_eq!(served["properties"]["time_limit"]["maximum"], test_config().max_solve_time.as_secs_f64());
}
