//! `obsloop export RUN_DIR --csv DIR`: a recording as one CSV per topic (`DIR/<topic>.csv`),
//! one row per sample in the order received, columns named by field (`recv_ns`, the header's
//! `seq` … `flags`, then `x0..x{n-1}`, `xhat0..`, `u0..` and so on), for pandas or MATLAB.

use std::io::Write;
use std::path::{Path, PathBuf};

use obsloop::runtime::record::{Dims, Payload};
use obsloop::runtime::replay::Recorded;

use super::CliError;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A run directory written by `obsloop run --record`.
    pub run_dir: PathBuf,
    /// Where the CSV files go (created if missing).
    #[arg(long)]
    pub csv: PathBuf,
}

pub fn main(a: Args) -> Result<(), CliError> {
    let rec = Recorded::load(&a.run_dir)?;
    let d = Dims {
        n: rec.scenario.n(),
        p: rec.scenario.p(),
        m: rec.scenario.m(),
    };
    std::fs::create_dir_all(&a.csv)
        .map_err(|e| CliError::Failed(format!("cannot create {}: {e}", a.csv.display())))?;
    write(&a.csv, d, &rec.states)?;
    write(&a.csv, d, &rec.measurements)?;
    write(&a.csv, d, &rec.estimates)?;
    write(&a.csv, d, &rec.controls)?;
    write(&a.csv, d, &rec.gains)?;
    write(&a.csv, d, &rec.statuses)?;
    Ok(())
}

/// `dir/<topic>.csv`: the receive time, then the payload's columns.
fn write<T: Payload>(dir: &Path, d: Dims, samples: &[(u64, T)]) -> Result<(), CliError> {
    let path = dir.join(format!("{}.csv", T::TOPIC.as_str()));
    let fail = |e: std::io::Error| CliError::Failed(format!("write {}: {e}", path.display()));
    let mut w = std::io::BufWriter::new(std::fs::File::create(&path).map_err(fail)?);
    let mut head = vec!["recv_ns".to_string()];
    head.extend(T::columns(d));
    writeln!(w, "{}", head.join(",")).map_err(fail)?;
    let mut cells = Vec::with_capacity(head.len());
    for (t, msg) in samples {
        cells.clear();
        cells.push(t.to_string());
        msg.cells(d, &mut cells);
        writeln!(w, "{}", cells.join(",")).map_err(fail)?;
    }
    w.flush().map_err(fail)?;
    println!("{}: {} rows", path.display(), samples.len());
    Ok(())
}
