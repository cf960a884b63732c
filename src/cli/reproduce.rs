//! `obsloop reproduce` (not built yet).

use super::CliError;

#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn main(_args: Args) -> Result<(), CliError> {
    Err(CliError::Failed("`reproduce` is not built yet".into()))
}
