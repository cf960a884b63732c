//! The controller process: `obsloop::runtime::service::main` runs its stage
//! (`obsloop::runtime::tasks::ControllerTask` on the stage runner, `obsloop::runtime::runner`).

fn main() -> std::process::ExitCode {
    obsloop::runtime::service::main(obsloop::runtime::Process::Controller)
}
