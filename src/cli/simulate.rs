//! `obsloop simulate` (not built yet).

use super::CliError;

#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn main(_args: Args) -> Result<(), CliError> {
    Err(CliError::Failed("`simulate` is not built yet".into()))
}
