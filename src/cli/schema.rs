//! `obsloop schema`: the message contract of a run, for processes written outside obsloop.

use std::path::PathBuf;

use obsloop::runtime::codegen;
use obsloop::runtime::contract::Contract;
use obsloop::runtime::report::RunInfo;
use obsloop::runtime::run_dir::RunDir;
use obsloop::runtime::settings::default_out;
use obsloop::runtime::topics::validate_run_id;

use super::CliError;

/// The id printed when no run is named.
const PLACEHOLDER: &str = "RUN_ID";

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// The run whose service names and files to print. With --json the run must have been
    /// started (its run.json is read, and printed as `run`); without --run-id the contract
    /// alone, for a placeholder id.
    #[arg(long)]
    pub run_id: Option<String>,
    /// Where the run's run.json is (default: runs/<run id>, as `obsloop run`'s --out).
    #[arg(long, requires = "run_id")]
    pub run_dir: Option<PathBuf>,
    /// A Python module of `ctypes.Structure`s (for the iceoryx2 wheel).
    #[arg(long, group = "format")]
    pub python: bool,
    /// A C11 header with `_Static_assert`s on every size and offset, wake-counter helpers, and
    /// the run's parameters once its run.json exists.
    #[arg(long, group = "format")]
    pub c: bool,
    /// JSON (the default).
    #[arg(long, group = "format")]
    pub json: bool,
}

/// The run's parameters from `<dir>/run.json`, checked to be run `run_id`'s.
fn read_run(run_id: &str, dir: &std::path::Path) -> Result<RunInfo, CliError> {
    let path = RunDir::new(dir).config();
    let text = std::fs::read_to_string(&path).map_err(|e| {
        CliError::Input(format!(
            "--run-id {run_id}: cannot read {} ({e}): start the run first (`obsloop run \
             --run-id {run_id} ...` writes it), pass its --out as --run-dir, or leave out \
             --run-id for the contract alone",
            path.display()
        ))
    })?;
    let info: RunInfo = serde_json::from_str(&text)
        .map_err(|e| CliError::Failed(format!("{}: not a run.json: {e}", path.display())))?;
    if info.run_id != run_id {
        return Err(CliError::Input(format!(
            "--run-id {run_id}: {} is run `{}`'s",
            path.display(),
            info.run_id
        )));
    }
    Ok(info)
}

pub fn main(a: Args) -> Result<(), CliError> {
    let run_id = a.run_id.as_deref().unwrap_or(PLACEHOLDER);
    validate_run_id(run_id).map_err(|e| CliError::Input(format!("--run-id: {e}")))?;
    let c = Contract::of(run_id);
    // The run's directory, when a run is named.
    let dir = (a.run_id.as_ref()).map(|id| a.run_dir.clone().unwrap_or_else(|| default_out(id)));
    let text = if a.python {
        codegen::python(&c)
    } else if a.c {
        // The run's parameters too once the launcher has written them (a C plant compiles
        // them in); before that, the contract alone.
        match &dir {
            Some(d) if RunDir::new(d).config().exists() => {
                codegen::c(&c.with_run(read_run(run_id, d)?))
            }
            _ => codegen::c(&c),
        }
    } else {
        match &dir {
            Some(d) => c.with_run(read_run(run_id, d)?).to_json(),
            None => c.to_json(),
        }
    };
    print!("{text}");
    if !text.ends_with('\n') {
        println!();
    }
    Ok(())
}
