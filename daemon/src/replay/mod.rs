//! Replay of recordings: what happened ([`summarize`]), whether the control law still decides
//! the same ([`verify`]), the recording in other formats ([`export_candump`], [`export_csv`]),
//! and its frames put back on a bus ([`playback`], `tandem-replay --to-bus`).
//!
//! Everything here reads a [`Recording`]; nothing on the daemon's
//! own path (the cycle, the recorder) depends on replay. The parts:
//!
//! | part       | what                                                                 |
//! |------------|----------------------------------------------------------------------|
//! | `verify`   | re-runs the control law on a recording and compares, message by message |
//! | `robot`    | robot files: layout, per-axis and per-bus views, [`verify_robot`], candump |
//! | `bus`      | [`ReplayClock`] and [`ReplayBus`], what the re-run runner runs on     |
//! | `summary`  | traffic, timing, events and moves, for a person                      |
//! | `export`   | candump and CSV                                                      |
//! | `playback` | frames back on a real bus at their recorded times                    |

mod bus;
mod export;
pub mod playback;
mod robot;
mod summary;
mod verify;

pub use bus::{ReplayBus, ReplayClock};
pub use export::{candump_line, export_candump, export_csv};
pub use robot::{RobotAxis, RobotBus, RobotFile, export_robot_candump, robot_file, verify_robot};
pub use summary::{DEFAULT_BITRATE, EventLine, IdCount, MoveStats, Percentiles, Summary, cob_name, summarize};
pub use verify::{Divergence, Exactness, ReplayError, VerifyReport, verify};

use crate::recording::Recording;
use crate::recording::schema::PROFILE_DEFAULT_KEY;

/// The recording's `config_toml` as it meant when it was made. Before the emulator's default
/// profile became `out_of_box`, a `[plant]` naming no `profile` had the `convenient` devices;
/// such a recording (without [`PROFILE_DEFAULT_KEY`]) gets `profile = "convenient"` said
/// outright, so it replays as it ran.
pub fn recorded_config_text(rec: &Recording) -> Option<String> {
    let text = rec.metadata.get("config_toml")?;
    if rec.metadata.contains_key(PROFILE_DEFAULT_KEY) {
        return Some(text.clone());
    }
    Some(with_profile_named(text))
}

/// `text` with `profile = "convenient"` after its `[plant]` header, unless the section names one.
fn with_profile_named(text: &str) -> String {
    let lines: Vec<&str> = text.lines().collect();
    let Some(at) = lines.iter().position(|l| l.trim() == "[plant]") else { return text.to_owned() };
    let section_end =
        lines[at + 1..].iter().position(|l| l.trim_start().starts_with('[')).map_or(lines.len(), |e| at + 1 + e);
    if lines[at + 1..section_end].iter().any(|l| l.trim_start().starts_with("profile")) {
        return text.to_owned();
    }
    let mut out = String::with_capacity(text.len() + 32);
    for (i, l) in lines.iter().enumerate() {
        out.push_str(l);
        out.push('\n');
        if i == at {
            out.push_str("profile = \"convenient\"\n");
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_older_plant_without_a_profile_was_the_convenient_one() {
        let old = "[axis]\nname = \"a\"\n[plant]\nseed = 1\n[plant.encoder]\nnode_id = 10\n";
        assert_eq!(
            with_profile_named(old),
            "[axis]\nname = \"a\"\n[plant]\nprofile = \"convenient\"\nseed = 1\n[plant.encoder]\nnode_id = 10\n"
        );
        let named = "[plant]\nprofile = \"out_of_box\"\n";
        assert_eq!(with_profile_named(named), named);
        assert_eq!(with_profile_named("[bus]\ninterface = \"can0\"\n"), "[bus]\ninterface = \"can0\"\n");
    }
}
