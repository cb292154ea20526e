//! Subcommands of the `hemirad` binary.

pub mod bench;
pub mod render;
pub mod serve;
