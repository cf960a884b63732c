//! The optimiser process: `obsloop::runtime::service::main` runs its stage
//! (`obsloop::runtime::optimiser`: synthesis, then one versioned gain set).

fn main() -> std::process::ExitCode {
    obsloop::runtime::service::main(obsloop::runtime::Process::Optimiser)
}
