//! The `hemirad` command line: a thin layer over the library. Each subcommand lives in `cli/`; the
//! benchmark is a binary of its own (`src/bin/hemirad-bench.rs`).

mod cli;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "hemirad", version, about = "Progressive-refinement hemicube radiosity for glTF 2.0 scenes")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Solve a scene and write images (and a JSON report).
    Render(cli::render::RenderArgs),
    /// Run the HTTP render service (jobs API, progressive snapshots, metrics).
    Serve(cli::serve::ServeArgs),
    /// Claim jobs from a shared database (--database) and solve them; serves health and metrics only.
    Worker(cli::serve::ServeArgs),
    /// Exit 0 if the local service answers GET /healthz with 200 (for container health checks).
    Healthcheck(cli::serve::HealthcheckArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Render(args) => cli::render::run(args),
        Command::Serve(args) => cli::serve::run(args),
        Command::Worker(args) => cli::serve::worker(args),
        Command::Healthcheck(args) => cli::serve::healthcheck(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
