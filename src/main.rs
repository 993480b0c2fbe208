//! The `damwatch` command line: parses arguments, starts logging and calls into the library.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// damwatch: deformation monitoring of dams, embankments and retaining walls from laser scans.
#[derive(Debug, Parser)]
#[command(
    name = "damwatch",
    version,
    about,
    long_about = None,
    after_help = "Examples:\n  damwatch demo                                     a simulated year through the real daemon\n  damwatch analyze ref.las cur.las --field-size 2   two scans, no configuration needed\n  damwatch check-config                             reads $DAMWATCH_CONFIG, else /etc/damwatch/damwatch.toml\n  damwatch run                                      the daemon (what damwatch.service runs)\n  damwatch status                                   last epochs, overdue structures, emails waiting\n  damwatch alerts list                              pending and firing alerts with their ids\n  damwatch alerts ack 12 --by \"J. Nowak\"            stops the reminders of alert 12\n  damwatch report --structure klimkowka-downstream  the latest epoch, field by field\n\nEvery command has --help with its own examples."
)]
struct Cli {
    /// The configuration file [default: $DAMWATCH_CONFIG, else /etc/damwatch/damwatch.toml].
    #[arg(long, global = true)]
    config: Option<std::path::PathBuf>,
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
    /// Process one scan of a configured structure and store its results and trends.
    #[command(
        after_help = "Examples:\n  damwatch ingest scans/2026-12-12T08-00.las --structure dam-downstream\n  damwatch --config ./damwatch.toml ingest scan.xyz --structure slope --columns 0,1,2"
    )]
    Ingest(damwatch::ingest::IngestArgs),
    /// Show an epoch's per-field results (vs the reference and the previous epoch).
    #[command(
        after_help = "Examples:\n  damwatch report --structure dam-downstream\n  damwatch report --structure dam-downstream --epoch 12 --format json"
    )]
    Report(damwatch::store::report::ReportArgs),
    /// Show the trend of a metric per field over the epochs.
    #[command(
        after_help = "Examples:\n  damwatch trend --structure dam-downstream --metric angle\n  damwatch trend --structure dam-downstream --field 002_005 --format json --plot trend.png"
    )]
    Trend(damwatch::store::report::TrendArgs),
    /// Export every field result of a structure as CSV or GeoJSON.
    #[command(
        after_help = "Examples:\n  damwatch export --structure dam-downstream > results.csv\n  damwatch export --structure dam-downstream --format geojson > fields.geojson"
    )]
    Export(damwatch::store::report::ExportArgs),
    /// Make another accepted epoch the reference (recorded with the reason).
    #[command(
        after_help = "Examples:\n  damwatch rebaseline dam-downstream 12 --reason \"joint 14 repaired\" --by \"A. Engineer\""
    )]
    Rebaseline(damwatch::ingest::RebaselineArgs),
    /// Run the daemon: watch the drop folders, process epochs, raise alerts, send emails.
    #[command(
        after_help = "Examples:\n  damwatch run                                   under systemd: damwatch.service runs this\n  damwatch --config ./damwatch.toml run          in the foreground; Ctrl-C stops it\n  RUST_LOG=debug damwatch run"
    )]
    Run,
    /// Validate the configuration and say what would be watched and alerted on.
    #[command(
        after_help = "Examples:\n  damwatch check-config\n  damwatch --config ./damwatch.toml check-config"
    )]
    CheckConfig,
    /// Print the commented example configuration.
    #[command(
        after_help = "Examples:\n  damwatch print-config > damwatch.toml\n  damwatch print-config | less"
    )]
    PrintConfig,
    /// Simulate a year of a wall and a slope into ./damwatch-demo/, run the daemon on it, show
    /// the alerts, emails and report.
    #[command(after_help = "Examples:\n  damwatch demo\n  cd /tmp && damwatch demo")]
    Demo(damwatch::demo::DemoArgs),
    /// List, acknowledge and silence alerts.
    #[command(
        after_help = "Examples:\n  damwatch alerts list\n  damwatch alerts ack 12 --by \"J. Nowak\" --note \"checked on site\"\n  damwatch alerts silence --structure klimkowka-downstream --for 2d --by \"J. Nowak\" --reason \"scaffolding\"\n  damwatch alerts unsilence 3 --by \"J. Nowak\""
    )]
    Alerts(damwatch::ops::AlertsArgs),
    /// Whether the daemon runs, and per structure: the last epoch, whether one is overdue, the
    /// alerts, the emails waiting and the last errors.
    #[command(
        after_help = "Examples:\n  damwatch status\n  damwatch status --format json\n  damwatch status --check                        for Nagios, Icinga, Zabbix, Checkmk: exit 0/1/2/3"
    )]
    Status(damwatch::ops::StatusArgs),
    /// Send a test email with the configured [smtp] and print what the server said.
    #[command(
        after_help = "Examples:\n  damwatch test-email                            to every configured recipient\n  damwatch test-email --to engineer@dam.example.org"
    )]
    TestEmail(damwatch::ops::TestEmailArgs),
    /// Write a consistent, checked copy of the database (safe while the daemon runs).
    #[command(
        after_help = "Examples:\n  damwatch backup --to /var/backups/damwatch --keep 14    dated copies, the newest 14 kept\n  damwatch backup --to /mnt/usb/damwatch-before-upgrade.db\n  damwatch backup --check /var/backups/damwatch/damwatch-20261213T031500Z.db    before restoring it"
    )]
    Backup(damwatch::store::backup::BackupArgs),
    /// Email every recipient that the daemon stopped (run by damwatch-down.service, systemd's
    /// OnFailure= of damwatch.service).
    #[command(
        after_help = "Examples:\n  damwatch notify-down                           as damwatch-down.service runs it\n  damwatch notify-down --print                   show the email without sending it"
    )]
    NotifyDown(damwatch::down::NotifyDownArgs),
}

/// Whether the command needs the configuration file to exist before it runs.
fn needs_config_file(command: &Command) -> bool {
    match command {
        Command::Analyze(_)
        | Command::Simulate(_)
        | Command::Info(_)
        | Command::PrintConfig
        | Command::Demo(_) => false,
        Command::Backup(a) => a.check.is_none(),
        // These fall back to the configuration the daemon last started with (`status --check`
        // says UNKNOWN itself when there is neither).
        Command::NotifyDown(_) => false,
        Command::Status(a) if a.check => false,
        _ => true,
    }
}

/// Commands whose only writes to a pipe or socket are their output on stdout (no email, no
/// daemon; the files they write are not pipes): for them a broken pipe means that whoever read
/// the output stopped reading.
fn only_prints(command: &Command) -> bool {
    matches!(
        command,
        Command::Analyze(_)
            | Command::Simulate(_)
            | Command::Info(_)
            | Command::Report(_)
            | Command::Trend(_)
            | Command::Export(_)
            | Command::Alerts(_)
            | Command::Status(_)
            | Command::CheckConfig
            | Command::PrintConfig
            // Its daemon sends no email: the demo's transport writes files.
            | Command::Demo(_)
    )
}

/// True when `e` comes from a write to a pipe whose reader is gone (`damwatch report | head`):
/// not a failure of the command, so it ends quietly, as other command-line tools do.
fn closed_output(e: &anyhow::Error) -> bool {
    use std::io::ErrorKind::BrokenPipe;
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == BrokenPipe)
            || c.downcast_ref::<serde_json::Error>()
                .is_some_and(|j| j.io_error_kind() == Some(BrokenPipe))
    })
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                // The demo prints its own summary; only the daemon's warnings go beside it.
                .unwrap_or_else(|_| {
                    tracing_subscriber::EnvFilter::new(if matches!(cli.command, Command::Demo(_)) {
                        "warn"
                    } else {
                        "info"
                    })
                }),
        )
        .with_writer(std::io::stderr)
        .init();
    let env = std::env::var_os(damwatch::config::ENV_PATH);
    let config = damwatch::config::resolve_path(cli.config.as_deref(), env.as_deref());
    if needs_config_file(&cli.command) && !config.exists() {
        eprintln!(
            "damwatch: {}",
            damwatch::config::not_found_message(
                &config,
                cli.config.is_some(),
                env.is_some_and(|e| !e.is_empty())
            )
        );
        return if matches!(cli.command, Command::Run) {
            ExitCode::from(damwatch::config::EXIT_CONFIG)
        } else {
            ExitCode::FAILURE
        };
    }
    let result = match &cli.command {
        Command::Analyze(a) => damwatch::analyze::run(a),
        Command::Simulate(a) => damwatch::simulate::run(a),
        Command::Info(a) => damwatch::info::run(a),
        Command::Ingest(a) => damwatch::ingest::run_ingest(&config, a),
        Command::Report(a) => damwatch::store::report::run_report(&config, a),
        Command::Trend(a) => damwatch::store::report::run_trend(&config, a),
        Command::Export(a) => damwatch::store::report::run_export(&config, a),
        Command::Rebaseline(a) => damwatch::ingest::run_rebaseline(&config, a),
        Command::Run => damwatch::daemon::run_main(&config),
        Command::CheckConfig => damwatch::config::check_config(&config),
        Command::Demo(a) => damwatch::demo::run(a),
        Command::Alerts(a) => damwatch::ops::run_alerts(&config, a),
        Command::Status(a) if a.check => {
            // Said instead of the fallback's error when the file does not exist and there is no
            // copy of the last good one either.
            let not_found = (!config.exists()).then(|| {
                damwatch::config::not_found_message(
                    &config,
                    cli.config.is_some(),
                    env.is_some_and(|e| !e.is_empty()),
                )
            });
            return ExitCode::from(damwatch::ops::run_status_check(&config, not_found));
        }
        Command::Status(a) => damwatch::ops::run_status(&config, a),
        Command::TestEmail(a) => damwatch::ops::run_test_email(&config, a),
        Command::Backup(a) => damwatch::store::backup::run_backup(&config, a),
        Command::NotifyDown(a) => damwatch::down::run_notify_down(&config, a),
        Command::PrintConfig => {
            damwatch::print_out(damwatch::config::EXAMPLE).map_err(anyhow::Error::from)
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        // `damwatch report | head`: the reader has what it wanted.
        Err(e) if only_prints(&cli.command) && closed_output(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("damwatch: {e:#}");
            if matches!(cli.command, Command::Run)
                && e.downcast_ref::<damwatch::config::ConfigError>().is_some()
            {
                ExitCode::from(damwatch::config::EXIT_CONFIG)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
