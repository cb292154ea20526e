//! The `hemirad` command line: a thin layer over the library. Each subcommand lives in `cli/`.

mod cli;

use clap::{Parser, Subcommand};
use peak_alloc::PeakAlloc;

/// Counts heap bytes (two relaxed atomics per allocation; the hot loops do not allocate) so the
/// benchmark can report each run's peak memory.
#[global_allocator]
static PEAK: PeakAlloc = PeakAlloc;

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
    /// Exit 0 if the local service answers GET /healthz with 200 (for container health checks).
    Healthcheck(cli::serve::HealthcheckArgs),
    /// Speed against error: sweep settings over analytic scenes and the Cornell box.
    Bench(cli::bench::BenchArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Render(args) => cli::render::run(args),
        Command::Serve(args) => cli::serve::run(args),
        Command::Healthcheck(args) => cli::serve::healthcheck(args),
        Command::Bench(args) => cli::bench::run(args, &|| {
            // (heap in use now, peak since the last call), then start a new peak window.
            let out = (PEAK.current_usage(), PEAK.peak_usage());
            PEAK.reset_peak_usage();
            out
        }),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
