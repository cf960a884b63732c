//! `obsloop schema`: the message contract of a run, for processes written outside obsloop.

use obsloop::runtime::contract::Contract;
use obsloop::runtime::topics::validate_run_id;

use super::CliError;

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// The run whose service names and files to print (a placeholder id if omitted).
    #[arg(long, default_value = "RUN_ID")]
    pub run_id: String,
    /// A Python module of `ctypes.Structure`s (for the iceoryx2 wheel).
    #[arg(long, group = "format")]
    pub python: bool,
    /// A C11 header with `_Static_assert`s on every size and offset.
    #[arg(long, group = "format")]
    pub c: bool,
    /// JSON (the default).
    #[arg(long, group = "format")]
    pub json: bool,
}

pub fn main(a: Args) -> Result<(), CliError> {
    validate_run_id(&a.run_id).map_err(|e| CliError::Input(format!("--run-id: {e}")))?;
    let c = Contract::of(&a.run_id);
    let text = if a.python {
        c.to_python()
    } else if a.c {
        c.to_c()
    } else {
        c.to_json()
    };
    print!("{text}");
    if !text.ends_with('\n') {
        println!();
    }
    Ok(())
}
