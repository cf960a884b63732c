//! `obsloop export RUN_DIR --csv DIR`: a recording as one CSV per topic (`DIR/<topic>.csv`),
//! one row per sample in the order received, columns named by field (`recv_ns`, the header's
//! `seq` … `flags`, then `x0..x{n-1}`, `xhat0..`, `u0..` and so on), for pandas or MATLAB.
//!
//! `obsloop export RUN_DIR --mcap OUT.mcap`: the recording as one MCAP file
//! ([`obsloop::runtime::mcap_export`]), for Foxglove and the other MCAP viewers.

use std::io::Write;
use std::path::{Path, PathBuf};

use obsloop::runtime::record::{Dims, Payload};
use obsloop::runtime::replay::Recorded;

use super::CliError;

#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("output").required(true).multiple(true).args(["csv", "mcap"])))]
pub struct Args {
    /// A run directory written by `obsloop run --record`.
    pub run_dir: PathBuf,
    /// Where the CSV files go (created if missing). At least one of --csv and --mcap.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Write the recording as this MCAP file (JSON messages with JSON schemas, and plot-ready
    /// `/plot/*` channels); replaced only once the new file is complete.
    #[arg(long)]
    pub mcap: Option<PathBuf>,
}

pub fn main(a: Args) -> Result<(), CliError> {
    let rec = Recorded::load(&a.run_dir)?;
    if let Some(out) = &a.mcap {
        let r = obsloop::runtime::mcap_export::export(&rec, out)?;
        let total: u64 = r.channels.values().sum();
        println!(
            "{}: {total} messages on {} channels, {} bytes",
            r.path,
            r.channels.len(),
            r.bytes
        );
    }
    let Some(csv) = &a.csv else { return Ok(()) };
    csv_files(&rec, csv)
}

fn csv_files(rec: &Recorded, csv: &Path) -> Result<(), CliError> {
    let d = Dims {
        n: rec.scenario.n(),
        p: rec.scenario.p(),
        m: rec.scenario.m(),
    };
    std::fs::create_dir_all(csv)
        .map_err(|e| CliError::Failed(format!("cannot create {}: {e}", csv.display())))?;
    write(csv, d, &rec.states)?;
    write(csv, d, &rec.measurements)?;
    write(csv, d, &rec.estimates)?;
    write(csv, d, &rec.controls)?;
    write(csv, d, &rec.gains)?;
    write(csv, d, &rec.statuses)?;
    Ok(())
}

/// `dir/<topic>.csv`: the receive time, then the payload's columns.
fn write<T: Payload>(dir: &Path, d: Dims, samples: &[(u64, T)]) -> Result<(), CliError> {
    let path = dir.join(format!("{}.csv", T::RECORDED.as_str()));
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
