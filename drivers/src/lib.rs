//! tandem-drivers: how tandem talks to drives and encoders.
//!
//! The [`bus::CanBus`] trait is the only I/O boundary: SocketCAN ([`socketcan_bus`]) and the
//! in-memory hub ([`bus::MemBus`]) implement it. The protocol modules are sans-IO: they turn
//! frames into typed values and back, and hold the CiA 402 state machines, so the daemon, the
//! emulator and the tests share one implementation of each protocol. Nothing here depends on
//! tokio or mcap.

pub mod bus;
pub mod candump;
pub mod cia301;
pub mod cia402;
pub mod cia406;
pub mod clock;
pub mod config_text;
pub mod eds;
pub mod frame;
pub mod ifname;
pub mod pdo;
pub mod rng;
pub mod sdo;
pub mod socketcan_bus;
pub mod units;

pub use bus::{BusError, CanBus, IdFilter, MemBus, MemEndpoint, Received, TxOrder};
pub use cia301::DecodeError;
pub use frame::Frame;
pub use ifname::IfName;
pub use units::{EncoderCounts, NodeId, PerMille};
