//! The `hemirad` binary, run for real.

use std::process::Command;

fn hemirad() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hemirad"))
}

#[test]
fn render_writes_png_exr_and_report_for_the_built_in_scene() {
    let dir = tempfile::tempdir().unwrap();
    let (png, exr, report) = (dir.path().join("c.png"), dir.path().join("c.exr"), dir.path().join("r.json"));
    let out = hemirad()
        .args([
            "render",
            "--elements",
            "600",
            "--hemicube",
            "32",
            "--width",
            "40",
            "--height",
            "30",
            "--threshold",
            "0.05",
        ])
        .arg("-o")
        .arg(&png)
        .arg("-o")
        .arg(&exr)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let img = image::open(&png).unwrap();
    assert_eq!((img.width(), img.height()), (40, 30));
    let lin = hemirad::output::decode_exr(&std::fs::read(&exr).unwrap()).unwrap();
    assert_eq!((lin.width, lin.height), (40, 30));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    for key in ["elements", "shots", "unshot_fraction", "stop_reason", "timings", "warnings", "surfaces"] {
        assert!(r.get(key).is_some(), "report lacks {key}: {r}");
    }
    assert_eq!(r["stop_reason"], "converged");
    assert!(r["unshot_fraction"].as_f64().unwrap() <= 0.05);
    let surfaces = r["surfaces"].as_array().unwrap();
    assert_eq!(surfaces.len(), 8);
    let light = surfaces.iter().find(|s| s["node"]["name"] == "light").unwrap();
    assert_eq!(light["material"]["name"], "light");
    assert!((light["area"].as_f64().unwrap() - 0.01365).abs() < 1e-6);
    // The light's radiance is its emission plus a little reflected light.
    let l = light["radiance"][0].as_f64().unwrap();
    assert!(l > 18.387 && l < 19.0, "{l}");
    for k in ["import", "mesh", "solve", "render", "encode"] {
        assert!(r["timings"][k].as_f64().unwrap() >= 0.0);
    }
}

/// `--time-limit` alone chooses the mesh and the hemicube resolution from a pilot solve; the report
/// says what it chose, and its settings in force mesh the scene the same way when given by hand
/// (what a restarted or remote job relies on). With an element budget given, nothing is planned.
#[test]
fn a_time_limit_chooses_the_mesh_and_the_report_says_how() {
    let dir = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| {
        let report = dir.path().join("r.json");
        let out = hemirad()
            .args(["render", "--width", "32", "--height", "24"])
            .args(args)
            .arg("-o")
            .arg(dir.path().join("c.png"))
            .arg("--report")
            .arg(&report)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
        (r, String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let (r, stderr) = run(&["--time-limit", "0.5"]);
    let plan = &r["budget"];
    assert_eq!(plan["time_limit"], 0.5, "{r}");
    assert!(stderr.contains("time limit 0.5 s: element budget"), "{stderr}");
    let (elements, hemicube) = (plan["elements"].as_u64().unwrap(), plan["hemicube"].as_u64().unwrap());
    assert!(elements >= 1 && hemicube >= 2 && hemicube % 2 == 0, "{plan}");
    assert!(plan["pilot"]["shots"].as_u64().unwrap() > 0, "the pilot solved: {plan}");
    assert!(plan["predicted_seconds"].as_f64().unwrap() > 0.0, "{plan}");
    assert_eq!((&r["settings"]["elements"], &r["settings"]["hemicube"]), (&plan["elements"], &plan["hemicube"]));
    assert!(r["timings"]["plan"].as_f64().unwrap() > 0.0);
    // The settings in force, given by hand, are the same mesh.
    let (again, _) = run(&["--elements", &elements.to_string(), "--hemicube", &hemicube.to_string()]);
    assert!(again["budget"].is_null(), "{again}");
    assert_eq!(again["elements"], r["elements"]);
    // A budget of one's own is never replanned.
    let (own, _) = run(&["--time-limit", "0.5", "--elements", "800"]);
    assert!(own["budget"].is_null(), "{own}");
    assert_eq!(own["settings"]["elements"], 800);
    assert_eq!(own["timings"]["plan"], 0.0);
}

#[test]
fn same_settings_give_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str| {
        let p = dir.path().join(name);
        let st = hemirad()
            .args(["render", "-q", "--elements", "500", "--hemicube", "32", "--width", "32", "--max-shots", "300"])
            .arg("-o")
            .arg(&p)
            .status()
            .unwrap();
        assert!(st.success());
        std::fs::read(p).unwrap()
    };
    assert_eq!(run("a.exr"), run("b.exr"));
}

#[test]
fn bad_arguments_fail_with_a_message() {
    let cases: &[(&[&str], &str)] = &[
        (&["render", "--hemicube", "33"], "even"),
        (&["render", "--threshold", "2"], "threshold"),
        (&["render", "-o", "out.jpg"], "unknown output format \"jpg\""),
        (&["render", "/nonexistent/scene.gltf"], "/nonexistent/scene.gltf"),
        (&["render", "--exposure", "bright"], "exposure"),
        (&["render", "--camera", "3"], "no camera 3"),
    ];
    let dir = tempfile::tempdir().unwrap();
    for (args, needle) in cases {
        let out = hemirad().current_dir(dir.path()).args(*args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
}

/// The benchmark's measuring apparatus stays out of the service: its counting allocator (on every
/// allocation of every thread) and its plotting crates link into `hemirad-bench` alone. Looked for
/// by crate name in each binary's symbols; finding them in the bench binary shows the search works.
#[test]
fn only_the_bench_binary_links_the_counting_allocator_and_plotters() {
    let bench = std::fs::read(env!("CARGO_BIN_EXE_hemirad-bench")).unwrap();
    let service = std::fs::read(env!("CARGO_BIN_EXE_hemirad")).unwrap();
    let holds = |bytes: &[u8], name: &str| bytes.windows(name.len()).any(|w| w == name.as_bytes());
    for name in ["peak_alloc", "plotters"] {
        assert!(holds(&bench, name), "hemirad-bench has no {name} symbols: the search cannot see them");
        assert!(!holds(&service, name), "the hemirad binary links {name}");
    }
    let help = Command::new(env!("CARGO_BIN_EXE_hemirad-bench")).arg("--help").output().unwrap();
    assert!(help.status.success() && String::from_utf8_lossy(&help.stdout).contains("--quick"));
    let gone = hemirad().arg("bench").output().unwrap();
    assert!(!gone.status.success(), "hemirad still has a bench subcommand");
}
