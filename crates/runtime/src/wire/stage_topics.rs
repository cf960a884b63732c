//! What each process of a run consumes and publishes.

pub use obsloop_core::process::Process;

use crate::wire::topics::Topic;

/// The topics a process consumes and publishes: the runtime's view of a [`Process`] (the core
/// names processes, the runtime owns topics).
pub trait StageTopics {
    /// The topic a loop stage publishes.
    fn output(self) -> Option<Topic>;
    /// The topic a loop stage consumes.
    fn input(self) -> Option<Topic>;
}

impl StageTopics for Process {
    fn output(self) -> Option<Topic> {
        match self {
            Self::Plant => Some(Topic::State),
            Self::Sensor => Some(Topic::Measurement),
            Self::Ekf => Some(Topic::Estimate),
            Self::Controller => Some(Topic::Control),
            Self::Optimiser => Some(Topic::Gains),
            Self::Recorder => None,
        }
    }

    fn input(self) -> Option<Topic> {
        match self {
            Self::Plant => Some(Topic::Control),
            Self::Sensor => Some(Topic::State),
            Self::Ekf => Some(Topic::Measurement),
            Self::Controller => Some(Topic::Estimate),
            Self::Optimiser | Self::Recorder => None,
        }
    }
}
