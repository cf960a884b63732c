//! What travels between the processes: every payload ([`msg`]) tied to its topic ([`message`]), the run's
//! topic names and quality of service ([`topics`]), which topics each process reads and writes
//! ([`stage_topics`]), and the transport error ([`error`]).

pub mod error;
pub mod message;
pub mod msg;
pub mod stage_topics;
pub mod topics;
