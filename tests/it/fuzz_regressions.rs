//! Every input the importer fuzz target (`fuzz/`) has crashed on, kept in `tests/fuzz-regressions/`
//! and run through the same checks (`invariants.rs`): each is refused with a reason, or imports,
//! solves and renders with finite light and a balanced energy ledger — and none panics, not even
//! inside the importer's `catch_unwind`.

use crate::invariants::check_gltf;
use hemirad::scene::{load_slice, NoExternal, SceneError};
use std::path::PathBuf;

fn inputs() -> Vec<PathBuf> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-regressions");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| matches!(p.extension().and_then(|x| x.to_str()), Some("gltf" | "glb")))
        .collect();
    files.sort();
    files
}

fn read(name: &str) -> Vec<u8> {
    std::fs::read(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-regressions").join(name)).unwrap()
}

/// The importer's reason for refusing a kept input (panics if it is accepted).
fn refusal(name: &str) -> String {
    match load_slice(&read(name), &NoExternal, name, &crate::invariants::limits()) {
        Ok(_) => panic!("{name} was accepted"),
        Err(e) => {
            assert!(!matches!(e, SceneError::ReaderPanic { .. }), "{name}: {e}");
            e.to_string()
        }
    }
}

#[test]
fn every_kept_crash_input_is_handled() {
    let files = inputs();
    assert!(!files.is_empty());
    for f in files {
        let bytes = std::fs::read(&f).unwrap();
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        let result = std::panic::catch_unwind(|| check_gltf(&bytes));
        assert!(result.is_ok(), "{name} fails the fuzz checks");
        println!("{name}: {:?}", result.unwrap());
    }
}

#[test]
fn a_position_accessor_that_does_not_exist_is_a_validation_error() {
    // gltf 1.4.1's validation looked the accessor up before checking the index (out of bounds).
    let e = refusal("position-accessor-missing.gltf");
    assert!(e.contains("POSITION") && e.contains("accessor 2 does not exist"), "{e}");
}

#[test]
fn a_glb_shorter_than_its_header_is_a_parse_error() {
    // gltf 1.4.1 computed `length - 12` unchecked (overflow).
    let e = refusal("glb-length-below-header.glb");
    assert!(e.contains("less than the header"), "{e}");
}

#[test]
fn images_must_have_a_source_the_crate_can_read() {
    // gltf 1.4.1's `Image::source` unwrapped the missing mimeType / uri.
    let e = refusal("image-view-without-mime-type.gltf");
    assert!(e.contains("images[0].mimeType: Missing"), "{e}");
    let e = refusal("image-without-uri-or-view.gltf");
    assert!(e.contains("images[0]: has neither a uri nor a bufferView"), "{e}");
}
