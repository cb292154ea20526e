//! Integration tests: one binary, a module per subject.

mod analytic;
mod cli;
mod closed;
mod common;
mod features;
mod hard;
mod import;
mod reference;
mod scenes;
mod server;
mod server_caps;
mod server_container;
mod server_durable;
mod server_faults;
mod server_process;
