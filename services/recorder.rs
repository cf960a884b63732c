//! The recorder process: `obsloop::runtime::service::main` runs it
//! (`obsloop::runtime::recorder`, the format in `obsloop::runtime::record`).

fn main() -> std::process::ExitCode {
    obsloop::runtime::service::main(obsloop::runtime::Process::Recorder)
}
