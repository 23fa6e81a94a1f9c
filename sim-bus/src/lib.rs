//! tandem-sim: the plant emulator, a first-class fake of the hardware.
//!
//! [`plant`] holds the mechanics (geared actuators, backlash, friction, encoders). The emulated
//! CiA 402 drives and the CiA 406 output encoder answer on any [`tandem_drivers::CanBus`] with
//! the frames real devices send, so the daemon cannot tell the emulator from hardware.

pub mod config;
pub mod emulator;
pub mod family;
pub mod faults;
pub mod od;
pub mod plant;
pub mod realtime;
