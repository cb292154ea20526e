//! Integration tests: one binary, a module per subject.

mod analytic;
mod bombs;
mod cancel;
mod cli;
mod closed;
mod common;
mod daylight;
mod features;
mod fuzz_regressions;
mod hard;
mod import;
mod invariants;
mod modes;
mod props;
mod reference;
mod scenes;
mod server;
mod server_caps;
mod server_container;
mod server_durable;
mod server_faults;
mod server_load;
mod server_process;
mod settings;
