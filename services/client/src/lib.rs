//! The client side of a running pipeline, shared by `flightctl` and the MAVLink bridge: a
//! command as a client asks for it and the commander's answer ([`command`]), a hot swap asked of
//! the supervisor and followed to its hand-over ([`swap`]), and text tables for the terminal
//! ([`columns`]).

pub mod columns;
pub mod command;
pub mod swap;
