//! The Dockerfile, checked statically (no container engine runs here): what the image must be and
//! do, read from the file itself and cross-checked against the binary and the sources.

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Instructions as (KEYWORD, arguments), with continuation lines joined and comments dropped.
fn instructions(text: &str) -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut current = String::new();
    for line in text.lines() {
        let t = line.trim();
        if current.is_empty() && (t.is_empty() || t.starts_with('#')) {
            continue;
        }
        if let Some(head) = t.strip_suffix('\\') {
            current.push_str(head);
            current.push(' ');
            continue;
        }
        current.push_str(t);
        let (kw, args) = current.split_once(char::is_whitespace).unwrap_or((&current, ""));
        out.push((kw.to_ascii_uppercase(), args.trim().to_owned()));
        current.clear();
    }
    out
}

/// The exec form `["a", "b"]` of an instruction's arguments, or `None` for the shell form.
fn exec_form(args: &str) -> Option<Vec<String>> {
    serde_json::from_str(args).ok()
}

fn hemirad(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_hemirad")).args(args).output().unwrap()
}

#[test]
fn the_dockerfile_builds_in_stages_and_runs_unprivileged_with_a_health_check() {
    let text = std::fs::read_to_string(root().join("Dockerfile")).unwrap();
    let all = instructions(&text);
    let stages: Vec<usize> = all.iter().enumerate().filter(|(_, (k, _))| k == "FROM").map(|(i, _)| i).collect();
    assert!(stages.len() >= 2, "multi-stage: a build stage and a runtime stage");
    // Pinned bases (a tag, never `latest`), build and runtime on the same Debian release.
    let images: Vec<String> = stages.iter().map(|&i| all[i].1.split_whitespace().next().unwrap().to_owned()).collect();
    for image in &images {
        let tag = image.rsplit_once(':').map(|t| t.1).unwrap_or("");
        assert!(!tag.is_empty() && tag != "latest", "unpinned base image {image}");
    }
    assert!(images[0].starts_with("rust:"), "{images:?}");
    let release = |image: &str| ["trixie", "bookworm"].into_iter().find(|r| image.contains(r));
    assert!(release(&images[0]).is_some() && release(&images[0]) == release(images.last().unwrap()), "{images:?}");

    let runtime = &all[*stages.last().unwrap()..];
    let find = |kw: &str| runtime.iter().filter(|(k, _)| k == kw).map(|(_, a)| a.as_str()).collect::<Vec<_>>();
    let user = find("USER");
    let user = user.last().expect("the runtime stage sets USER");
    assert!(!["root", "0", "0:0"].contains(user), "runs as root: {user}");
    assert!(find("EXPOSE").contains(&"8080"));
    let env = find("ENV").join(" ");
    assert!(env.contains("HEMIRAD_LISTEN=0.0.0.0:8080"), "listens on all interfaces inside: {env}");

    let entry = exec_form(find("ENTRYPOINT").last().expect("ENTRYPOINT")).expect("exec-form ENTRYPOINT");
    assert_eq!(entry.last().map(String::as_str), Some("serve"), "{entry:?}");
    let health = find("HEALTHCHECK");
    let health = health.last().expect("HEALTHCHECK");
    let cmd = health.split_once("CMD").expect("HEALTHCHECK CMD").1.trim();
    let cmd = exec_form(cmd).expect("exec-form HEALTHCHECK (no shell or curl in the image)");
    assert_eq!(cmd[0], entry[0], "the health check runs the same binary");
    assert_eq!(cmd.last().map(String::as_str), Some("healthcheck"));
    assert!(find("COPY").iter().any(|c| c.starts_with("scenes/")), "ships scenes/");

    // The binary has the subcommands and environment variables the image relies on.
    assert!(hemirad(&["healthcheck", "--help"]).status.success());
    let help = String::from_utf8(hemirad(&["serve", "--help"]).stdout).unwrap();
    for var in env.split_whitespace().filter_map(|kv| kv.split_once('=')).map(|(k, _)| k) {
        if var.starts_with("HEMIRAD_") {
            assert!(help.contains(var), "hemirad serve does not read {var}");
        }
    }
}

/// Every file the sources under `dir` (but not under `skip`) embed at compile time, relative to the
/// crate root.
fn embedded_files(dir: &Path, skip: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p == skip {
            continue;
        }
        if p.is_dir() {
            embedded_files(&p, skip, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            let text = std::fs::read_to_string(&p).unwrap();
            for m in ["include_bytes!(\"", "include_str!(\""] {
                for piece in text.split(m).skip(1) {
                    let rel = piece.split('"').next().unwrap();
                    let abs = p.parent().unwrap().join(rel);
                    let norm: PathBuf = abs.components().fold(PathBuf::new(), |mut acc, c| {
                        match c {
                            std::path::Component::ParentDir => {
                                acc.pop();
                            }
                            other => acc.push(other),
                        }
                        acc
                    });
                    out.push(norm.strip_prefix(root()).unwrap().to_path_buf());
                }
            }
            // sqlx's `migrate!` embeds a folder named relative to the crate root.
            for piece in text.split("sqlx::migrate!(\"").skip(1) {
                let rel = piece.split('"').next().unwrap().trim_start_matches("./");
                out.push(PathBuf::from(rel));
            }
        }
    }
}

#[test]
fn the_build_context_holds_everything_the_build_embeds() {
    let text = std::fs::read_to_string(root().join("Dockerfile")).unwrap();
    let build_stage: Vec<(String, String)> =
        instructions(&text).into_iter().skip(1).take_while(|(k, _)| k != "FROM").collect();
    let copied: Vec<String> = build_stage
        .iter()
        .filter(|(k, _)| k == "COPY")
        .flat_map(|(_, a)| {
            let words: Vec<&str> = a.split_whitespace().filter(|w| !w.starts_with("--")).collect();
            words[..words.len() - 1].iter().map(|w| w.trim_end_matches('/').to_owned()).collect::<Vec<_>>()
        })
        .collect();
    let ignore = std::fs::read_to_string(root().join(".dockerignore")).unwrap();
    let lines: Vec<&str> = ignore.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).collect();
    assert_eq!(lines.first(), Some(&"*"), ".dockerignore is an allow-list");
    let allowed: Vec<&str> =
        lines.iter().filter_map(|l| l.strip_prefix('!')).map(|l| l.trim_end_matches('/')).collect();
    for c in &copied {
        assert!(allowed.iter().any(|a| c == a || c.starts_with(&format!("{a}/"))), "{c} is copied but ignored");
    }
    // The image builds the service binary alone; `src/bin/` holds the others (the benchmark, which
    // embeds its plot's font), which the build stage never compiles.
    let build = build_stage.iter().find(|(k, a)| k == "RUN" && a.contains("cargo build")).expect("a cargo build");
    assert!(build.1.contains("--bin hemirad "), "the image builds more than the service: {}", build.1);
    let mut files = Vec::new();
    embedded_files(&root().join("src"), &root().join("src/bin"), &mut files);
    assert!(files.iter().any(|f| f.ends_with("api/openapi.yaml")), "{files:?}");
    for f in files {
        let f = f.to_string_lossy().replace('\\', "/");
        assert!(
            copied.iter().any(|c| f == *c || f.starts_with(&format!("{c}/"))),
            "the build embeds {f}, which the Dockerfile's build stage does not copy"
        );
    }
}
