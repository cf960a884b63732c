//! For outside processes: the contract as data ([`contract`]: layouts, topics, QoS, rules),
//! rendered as a Python module and a C header ([`codegen`]).

pub mod codegen;
pub mod contract;
