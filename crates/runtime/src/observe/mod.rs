//! What a run says about itself: histograms, the live telemetry topic and the report files
//! ([`telemetry`]), each process's report and the run summary ([`report`]), and the live board
//! `obsloop top` reads ([`board`]).

pub mod board;
pub mod report;
pub mod telemetry;
