//! The processes: the one runner of the processes beside the loop ([`side`]), the optimiser
//! ([`optimiser`]) and the recorder ([`recorder`]) on it, and the whole `main` of a service
//! binary ([`service`]).

pub mod optimiser;
pub mod recorder;
pub mod service;
pub mod side;
