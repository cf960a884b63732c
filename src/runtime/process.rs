//! What each process of a run consumes and publishes.

pub use crate::process::Process;

use super::topics::Topic;

impl Process {
    /// The topic a loop stage publishes.
    pub fn output(self) -> Option<Topic> {
        match self {
            Self::Plant => Some(Topic::State),
            Self::Sensor => Some(Topic::Measurement),
            Self::Ekf => Some(Topic::Estimate),
            Self::Controller => Some(Topic::Control),
            Self::Optimiser => Some(Topic::Gains),
            Self::Recorder => None,
        }
    }

    /// The topic a loop stage consumes.
    pub fn input(self) -> Option<Topic> {
        match self {
            Self::Plant => Some(Topic::Control),
            Self::Sensor => Some(Topic::State),
            Self::Ekf => Some(Topic::Measurement),
            Self::Controller => Some(Topic::Estimate),
            Self::Optimiser | Self::Recorder => None,
        }
    }
}
