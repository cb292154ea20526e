//! glTF/GLB bytes → import → meshing → a tiny solve → a tiny render, checking every invariant
//! (`tests/it/invariants.rs`, shared with the regression tests).

#![no_main]

#[path = "../../tests/it/invariants.rs"]
mod invariants;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    invariants::check_gltf(data);
});
