//! The recorder against the library's own limit, in one run:
//! - records per second and bytes per frame through tandem's recorder (ring, thread, JSON,
//!   chunked zstd MCAP), fed as fast as it takes them, with 0 drops;
//! - the same messages written by a bare `mcap` writer loop with the same options;
//! - the recorder thread's CPU share at the default cycle rate (1 kHz: SYNC, 2 TPDOs, encoder
//!   TPDO, 2 RPDOs, heartbeat share, and one cycle record per ms).
//!
//!     cargo bench -p tandem-daemon --bench recorder

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::time::{Duration, Instant};

use tandem_daemon::recording::{self, RecorderConfig};
use tandem_daemon::telemetry::{CycleRecord, Direction, FrameRecord, Record};
use tandem_drivers::Frame;

fn frame(id: u16, len: usize, k: u64) -> Frame {
    let bytes = k.to_le_bytes();
    Frame::new(id, &bytes[..len]).unwrap_or_default()
}

/// One control cycle's worth of records at cycle `k`.
fn cycle_records(k: u64, out: &mut Vec<Record>) {
    let t_ns = k * 1_000_000;
    let f = |fr: Frame, d: Direction| Record::Frame(FrameRecord { t_ns, direction: d, frame: fr, kernel_ts_ns: None });
    out.push(f(frame(0x080, 0, k), Direction::Tx));
    out.push(f(frame(0x181, 8, k), Direction::Rx));
    out.push(f(frame(0x182, 8, k), Direction::Rx));
    out.push(f(frame(0x28A, 4, k), Direction::Rx));
    out.push(f(frame(0x201, 4, k), Direction::Tx));
    out.push(f(frame(0x202, 4, k), Direction::Tx));
    out.push(Record::Cycle(CycleRecord {
        cycle: k,
        t_ns,
        n_drives: 2,
        output_rad: k as f64 * 1e-6,
        ..CycleRecord::default()
    }));
}

fn temp(name: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("tandem-bench-{}-{name}.mcap", std::process::id()))
}

/// CPU time (user + system) of this process's thread named `name`, in clock ticks.
fn thread_ticks(name: &str) -> Option<u64> {
    for e in std::fs::read_dir("/proc/self/task").ok()?.flatten() {
        let comm = std::fs::read_to_string(e.path().join("comm")).unwrap_or_default();
        if comm.trim() == name {
            let stat = std::fs::read_to_string(e.path().join("stat")).ok()?;
            let rest = stat.rsplit_once(')')?.1;
            let f: Vec<&str> = rest.split_whitespace().collect();
            let utime: u64 = f.get(11)?.parse().ok()?;
            let stime: u64 = f.get(12)?.parse().ok()?;
            return Some(utime + stime);
        }
    }
    None
}

fn main() {
    // Skip when cargo runs benches as tests (`cargo test --benches`).
    if std::env::args().any(|a| a == "--test" || a == "--list") {
        return;
    }
    let cycles = 40_000u64;
    let mut records = Vec::with_capacity(cycles as usize * 7);
    for k in 0..cycles {
        cycle_records(k, &mut records);
    }
    let frames = records.iter().filter(|r| matches!(r, Record::Frame(_))).count() as u64;

    // 1. tandem's recorder, flat out.
    let path = temp("flat");
    let t0 = Instant::now();
    let (mut sink, rec) = match recording::start(RecorderConfig::new(&path), &[]) {
        Ok(x) => x,
        Err(e) => panic!("{e}"),
    };
    sink.set_lossless(true);
    for r in &records {
        sink.push(*r);
    }
    let stats = match rec.finish() {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    };
    let tandem_s = t0.elapsed().as_secs_f64();
    let size = std::fs::metadata(&path).map_or(0, |m| m.len());

    // 2. The same messages through a bare mcap writer with the same options.
    let file = match recording::read(&path) {
        Ok(f) => f,
        Err(e) => panic!("{e}"),
    };
    let bare_path = temp("bare");
    let t1 = Instant::now();
    {
        let out =
            BufWriter::with_capacity(64 * 1024, std::fs::File::create(&bare_path).unwrap_or_else(|e| panic!("{e}")));
        let mut w = mcap::WriteOptions::new()
            .use_chunks(true)
            .chunk_size(Some(1024 * 1024))
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0)
            .create(out)
            .unwrap_or_else(|e| panic!("{e}"));
        let mut channels = BTreeMap::new();
        for topic in ["/can/frames", "/control/cycle", "/events"] {
            let schema = w.add_schema(topic, "jsonschema", b"{}").unwrap_or_else(|e| panic!("{e}"));
            let ch = w.add_channel(schema, topic, "json", &BTreeMap::new()).unwrap_or_else(|e| panic!("{e}"));
            channels.insert(topic.to_string(), ch);
        }
        for m in &file.messages {
            let header = mcap::records::MessageHeader {
                channel_id: channels[&m.topic],
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.log_time,
            };
            w.write_to_known_channel(&header, &m.data).unwrap_or_else(|e| panic!("{e}"));
        }
        w.finish().unwrap_or_else(|e| panic!("{e}"));
    }
    let bare_s = t1.elapsed().as_secs_f64();
    let n = stats.messages as f64;
    println!(
        "recorder: {} messages ({} frames) in {:.3} s = {:.0} messages/s, {:.0} frames/s, {} dropped",
        stats.messages,
        frames,
        tandem_s,
        n / tandem_s,
        frames as f64 / tandem_s,
        stats.dropped
    );
    println!(
        "recorder: {:.1} bytes per frame on disk (file {} bytes, zstd, 1 MiB chunks)",
        size as f64 / frames as f64,
        size
    );
    println!(
        "bare mcap loop: {} messages in {:.3} s = {:.0} messages/s",
        file.messages.len(),
        bare_s,
        file.messages.len() as f64 / bare_s
    );
    println!("ratio tandem / bare: {:.2}", (n / tandem_s) / (file.messages.len() as f64 / bare_s));
    println!(
        "saturated 1 Mbit/s bus: about 9009 frames/s (8-byte frames, no stuffing); recorder margin {:.0}x",
        frames as f64 / tandem_s / 9009.0
    );

    // 3. CPU share at the default cycle rate, 5 s of 1 kHz cycles.
    let path3 = temp("rate");
    let (mut sink, rec) = match recording::start(RecorderConfig::new(&path3), &[]) {
        Ok(x) => x,
        Err(e) => panic!("{e}"),
    };
    let secs = 5u64;
    let start_ticks = thread_ticks("tandem-recorder").unwrap_or(0);
    let t2 = Instant::now();
    let mut buf = Vec::with_capacity(8);
    for k in 0..secs * 1000 {
        buf.clear();
        cycle_records(k, &mut buf);
        for r in &buf {
            sink.push(*r);
        }
        let next = Duration::from_millis(k + 1);
        if let Some(wait) = next.checked_sub(t2.elapsed()) {
            std::thread::sleep(wait);
        }
    }
    let ticks = thread_ticks("tandem-recorder").unwrap_or(0) - start_ticks;
    let wall = t2.elapsed().as_secs_f64();
    let dropped = sink.dropped();
    let _ = rec.finish();
    let tck = 100.0; // USER_HZ on Linux
    println!(
        "recorder thread at 1 kHz: {:.2} s CPU in {:.2} s = {:.1} % of one core, {} dropped",
        ticks as f64 / tck,
        wall,
        ticks as f64 / tck / wall * 100.0,
        dropped
    );
    for p in [path, bare_path, path3] {
        std::fs::remove_file(p).ok();
    }

    // 4. Rotation off and on, side by side: flat out (as 1.), then paced at 10x a saturated
    //    1 Mbit/s bus through a ring that drops (as the real-time control thread pushes).
    for (name, rotate) in [("off", false), ("on: 1 MiB or 1 s segments, keep 5", true)] {
        let dir = std::env::temp_dir().join(format!("tandem-bench-{}-rotate-{rotate}", std::process::id()));
        let make = |tag: &str| {
            let mut c = RecorderConfig::new(dir.join(format!("{tag}.mcap")));
            if rotate {
                c.rotate_bytes = Some(1024 * 1024);
                c.rotate_ns = Some(1_000_000_000);
                c.keep_files = Some(5);
            }
            c
        };
        let t0 = Instant::now();
        let (mut sink, rec) = recording::start(make("flat"), &[]).unwrap_or_else(|e| panic!("{e}"));
        sink.set_lossless(true);
        for r in &records {
            sink.push(*r);
        }
        let flat = rec.finish().unwrap_or_else(|e| panic!("{e}"));
        let flat_s = t0.elapsed().as_secs_f64();

        let frames_per_s = 10 * 9009;
        let cycles_per_ms = frames_per_s / 6 / 1000; // 6 frames and 1 cycle record per group
        let secs = 3u64;
        let (mut sink, rec) = recording::start(make("paced"), &[]).unwrap_or_else(|e| panic!("{e}"));
        let t1 = Instant::now();
        let mut buf = Vec::with_capacity(8 * cycles_per_ms as usize);
        for ms in 0..secs * 1000 {
            buf.clear();
            for j in 0..cycles_per_ms {
                cycle_records(ms * cycles_per_ms + j, &mut buf);
            }
            for r in &buf {
                sink.push(*r);
            }
            if let Some(wait) = Duration::from_millis(ms + 1).checked_sub(t1.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        let paced_wall = t1.elapsed().as_secs_f64();
        let paced = rec.finish().unwrap_or_else(|e| panic!("{e}"));
        println!(
            "rotation {name}: flat out {:.0} frames/s ({} files); paced {:.0} frames/s for {paced_wall:.1} s: {} dropped, {} files",
            flat.frames as f64 / flat_s,
            flat.files,
            paced.frames as f64 / paced_wall,
            paced.dropped,
            paced.files
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
