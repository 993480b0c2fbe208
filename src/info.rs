//! `damwatch info FILE`: what a point-cloud file holds. Not implemented yet.

/// `damwatch info` options.
#[derive(Debug, Clone, clap::Args)]
pub struct InfoArgs {
    /// The file.
    pub file: std::path::PathBuf,
}

/// Runs `damwatch info`.
pub fn run(args: &InfoArgs) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("info is not implemented yet")
}
