//! Replay of recordings: what happened ([`summarize`]), whether the control law still decides
//! the same ([`verify`]), the recording in other formats ([`export_candump`], [`export_csv`]),
//! and its frames put back on a bus ([`playback`], `tandem-replay --to-bus`).
//!
//! Everything here reads a [`Recording`](crate::recording::Recording); nothing on the daemon's
//! own path (the cycle, the recorder) depends on replay. The parts:
//!
//! | part       | what                                                                 |
//! |------------|----------------------------------------------------------------------|
//! | `verify`   | re-runs the control law on a recording and compares, message by message |
//! | `bus`      | [`ReplayClock`] and [`ReplayBus`], what the re-run runner runs on     |
//! | `summary`  | traffic, timing, events and moves, for a person                      |
//! | `export`   | candump and CSV                                                      |
//! | `playback` | frames back on a real bus at their recorded times                    |

mod bus;
mod export;
pub mod playback;
mod summary;
mod verify;

pub use bus::{ReplayBus, ReplayClock};
pub use export::{candump_line, export_candump, export_csv};
pub use summary::{DEFAULT_BITRATE, EventLine, IdCount, MoveStats, Percentiles, Summary, cob_name, summarize};
pub use verify::{Divergence, Exactness, ReplayError, VerifyReport, verify};
