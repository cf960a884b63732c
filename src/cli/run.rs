//! `obsloop run` (not built yet).

use super::CliError;

#[derive(Debug, clap::Args)]
pub struct Args {}

impl Args {
    /// The arguments of a bare `obsloop run`, for `obsloop` with no subcommand.
    pub fn defaults() -> Self {
        #[derive(clap::Parser)]
        struct Bare {
            #[command(flatten)]
            args: Args,
        }
        <Bare as clap::Parser>::parse_from(["run"]).args
    }
}

pub fn main(_args: Args) -> Result<(), CliError> {
    Err(CliError::Failed("`run` is not built yet".into()))
}
