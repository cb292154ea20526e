//! Subcommands of the `hemirad` binary.

pub mod render;
pub mod serve;
