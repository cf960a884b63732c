//! The loop: the one stage runner ([`runner`]), the four stages as its tasks ([`tasks`]), how a
//! stage waits for its input ([`waiter`]), the plant's tick schedule ([`schedule`]) and which
//! core and priority each process gets ([`placement`]).

pub mod placement;
pub mod runner;
pub mod schedule;
pub mod tasks;
pub mod waiter;
