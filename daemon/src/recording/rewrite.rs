//! Recovery: a [`Recording`] read back (a file cut short by a crash, say) written out again as
//! a whole, finished MCAP file. It uses both the reading side (its input) and the writing side's
//! parts (config, output, segment trailer), so it sits above both; neither depends on it.

use std::io::Seek;

use mcap::records::{MessageHeader, Metadata};

use super::config::{RecorderConfig, RecorderError, RecorderStats, validate, write_options};
use super::output::{Output, open_file};
use super::reader::Recording;
use super::rotation::{Counts, add_channels, stats_metadata};
use super::schema::{ChannelIndex, METADATA_NAME, channels_of};

/// Writes `rec` as a new, finished MCAP file at `cfg.path`: the `tandem` metadata, the channels
/// and every message with its original log time and sequence number, chunked and compressed as
/// `cfg` says. This is how a file cut short by a crash becomes one that strict readers accept.
pub fn rewrite(rec: &Recording, cfg: &RecorderConfig) -> Result<RecorderStats, RecorderError> {
    validate(cfg)?;
    let path = &cfg.path;
    let out = open_file(path, true)?;
    let start_err = |source| RecorderError::Start { path: path.clone(), source };
    let mut writer = write_options(cfg).create(out).map_err(start_err)?;
    let metadata = Metadata { name: METADATA_NAME.to_owned(), metadata: rec.metadata.clone() };
    writer.write_metadata(&metadata).map_err(start_err)?;
    // A robot file's channels come from its metadata, as the recorder made them.
    let channels = channels_of(&rec.metadata);
    let channel_ids = add_channels(&mut writer, &channels).map_err(start_err)?;
    let mut counts = Counts::of(&channels);
    for m in &rec.messages {
        let Some(i) = channels.iter().position(|c| c.topic == m.topic) else { continue };
        let header = MessageHeader {
            channel_id: channel_ids[i],
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.log_time,
        };
        writer.write_to_known_channel(&header, &m.data).map_err(|source| RecorderError::Write {
            path: path.clone(),
            messages: counts.total(),
            source,
        })?;
        counts.per[i] += 1;
    }
    let write_err = |source| RecorderError::Write { path: path.clone(), messages: counts.total(), source };
    let dropped = rec.stats.get("dropped").and_then(|d| d.parse().ok()).unwrap_or(0);
    let mut trailer = stats_metadata(&counts, dropped);
    trailer.metadata.insert("recovered".to_owned(), "true".to_owned());
    writer.write_metadata(&trailer).map_err(write_err)?;
    writer.finish().map_err(write_err)?;
    let mut out = writer.into_inner();
    let close = |source| RecorderError::Close { path: path.clone(), source };
    let bytes = out.stream_position().map_err(close)?;
    out.close().map_err(close)?;
    let c = |k| counts.of_kind(k);
    Ok(RecorderStats {
        messages: counts.total(),
        frames: c(ChannelIndex::Frames),
        cycles: c(ChannelIndex::Cycle),
        events: c(ChannelIndex::Events),
        commands: c(ChannelIndex::Commands),
        send_errors: c(ChannelIndex::SendErrors),
        dropped,
        files: 1,
        bytes,
        ..RecorderStats::default()
    })
}

#[cfg(test)]
// The workspace warns on unwrap/expect; a failing unwrap is how a test fails.
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::recording::samples::{remove_quietly, sample_records, temp_path};
    use crate::recording::{reader, writer};

    #[test]
    fn a_file_cut_short_becomes_a_whole_one_with_the_same_messages() {
        let path = temp_path("rewrite-src");
        let cfg = RecorderConfig { chunk_size_bytes: 4096, ..RecorderConfig::new(&path) };
        let (mut sink, recorder) = writer::start(cfg, &[("config_toml", "a = 1\n")]).unwrap();
        for r in sample_records(3000) {
            sink.push(r);
        }
        recorder.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() * 3 / 4]).unwrap();
        let (part, damage) = reader::read_truncated(&path).unwrap();
        assert!(damage.is_some() && !part.messages.is_empty());

        let fixed = temp_path("rewrite-dst");
        let stats = rewrite(&part, &RecorderConfig::new(&fixed)).unwrap();
        let again = reader::read(&fixed).unwrap();
        assert_eq!(again.messages, part.messages);
        assert_eq!(again.metadata, part.metadata);
        assert_eq!(again.stats["recovered"], "true");
        assert_eq!(stats.messages, part.messages.len() as u64);
        assert_eq!(stats.bytes, std::fs::metadata(&fixed).unwrap().len());
        remove_quietly(&path);
        remove_quietly(&fixed);
    }
}
