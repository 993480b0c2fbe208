//! The `damwatch` command line: parses arguments, starts logging and calls into the library.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// damwatch: deformation monitoring of dams, embankments and retaining walls from laser scans.
#[derive(Debug, Parser)]
#[command(name = "damwatch", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Compare two epochs field by field with the cluster algorithm.
    #[command(
        after_help = "Examples:\n  damwatch analyze ref.las cur.las --field-size 2 --surface concrete\n  damwatch analyze ref.laz cur.laz --field-size 2x3 --format json --raster change.png\n  damwatch analyze ref.e57 cur.e57 --outward=-0.2,0.9,0.1"
    )]
    Analyze(Box<damwatch::analyze::AnalyzeArgs>),
    /// Write synthetic epochs of a wall or a slope with known deformations.
    Simulate(Box<damwatch::simulate::SimulateArgs>),
    /// Show what a point-cloud file holds: format, points, bounds, scans, scanner positions.
    Info(damwatch::info::InfoArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let result = match &cli.command {
        Command::Analyze(a) => damwatch::analyze::run(a),
        Command::Simulate(a) => damwatch::simulate::run(a),
        Command::Info(a) => damwatch::info::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("damwatch: {e:#}");
            ExitCode::FAILURE
        }
    }
}
