//! The host: stop signals, the monotonic clock and absolute-deadline sleeps, and the one
//! poll-until-a-deadline helper.

pub mod clock;
pub mod poll;
pub mod signal;
