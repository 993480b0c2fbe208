//! Synthetic epochs of a wall or a slope with known deformations. Not implemented yet.

/// `damwatch simulate` options.
#[derive(Debug, Clone, clap::Args)]
pub struct SimulateArgs {
    /// Output folder.
    #[arg(long, default_value = ".")]
    pub out: std::path::PathBuf,
}

/// Runs `damwatch simulate`.
pub fn run(args: &SimulateArgs) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("simulate is not implemented yet")
}
