#!/usr/bin/env python3
"""Count what MCAP files hold, with the `mcap` package from PyPI: a reader tandem does not contain.

For each FILE it reads the file twice: once record by record from the start (the stream reader,
every chunk's CRC checked, the end magic required) and once through the summary section and the
chunk indexes (the seeking reader, CRCs checked). It prints one JSON object per file on stdout:
message counts per topic (both ways, and from the summary's statistics record), frames per
direction and per CAN id (from the /can/frames payloads), events per kind, and the metadata and
attachment names. A file either reader refuses gives {"file": ..., "error": "..."}.
"""
import json
import sys
from collections import Counter

from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Statistics
from mcap.stream_reader import StreamReader


def stream_counts(path):
    topics = {}
    per_topic = Counter()
    metadata, attachments = [], []
    stats = None
    with open(path, "rb") as f:
        for record in StreamReader(f, skip_magic=False, emit_chunks=False, validate_crcs=True).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message):
                per_topic[topics[record.channel_id]] += 1
            elif isinstance(record, Metadata):
                metadata.append(record.name)
            elif isinstance(record, Attachment):
                attachments.append(record.name)
            elif isinstance(record, Statistics):
                stats = record
    return per_topic, metadata, attachments, stats


def seeking_counts(path):
    per_topic = Counter()
    frames = Counter()
    per_id = Counter()
    events = Counter()
    cycles = 0
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            per_topic[channel.topic] += 1
            if channel.topic == "/can/frames":
                m = json.loads(message.data)
                raw = m["id"] | (0x80000000 if m["extended"] else 0) | (0x40000000 if m["rtr"] else 0)
                raw |= 0x20000000 if m["error"] else 0
                frames[m["direction"]] += 1
                per_id["%s:%X" % (m["direction"], raw)] += 1
            elif channel.topic == "/events":
                events[json.loads(message.data)["kind"]] += 1
            elif channel.topic == "/control/cycle":
                cycles += 1
        channel_counts = {}
        if summary is not None and summary.statistics is not None:
            for cid, n in summary.statistics.channel_message_counts.items():
                channel_counts[summary.channels[cid].topic] = n
    return per_topic, frames, per_id, events, cycles, channel_counts


def main():
    for path in sys.argv[1:]:
        try:
            s_topics, metadata, attachments, stats = stream_counts(path)
            topics, frames, per_id, events, cycles, stat_counts = seeking_counts(path)
            out = {
                "file": path,
                "stream_per_topic": dict(s_topics),
                "per_topic": dict(topics),
                "statistics_per_topic": stat_counts,
                "statistics_messages": stats.message_count if stats else None,
                "frames_tx": frames["tx"],
                "frames_rx": frames["rx"],
                "per_id": dict(per_id),
                "events_by_kind": dict(events),
                "cycles": cycles,
                "metadata": metadata,
                "attachments": attachments,
            }
        except Exception as e:  # one line per refused file; the Rust side fails the test
            out = {"file": path, "error": "%s: %s" % (type(e).__name__, e)}
        print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
