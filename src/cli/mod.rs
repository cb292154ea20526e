//! Subcommands of the `hemirad` binary.

pub mod render;
