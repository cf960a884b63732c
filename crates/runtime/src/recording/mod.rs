//! Record and replay: the recording format ([`record`]), a recording through the EKF and
//! controller again, compared bit for bit ([`replay`]), and its MCAP export ([`mcap_export`]).

pub mod mcap_export;
pub mod record;
pub mod replay;
