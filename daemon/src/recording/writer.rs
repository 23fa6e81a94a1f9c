//! The writer thread (`tandem-recorder`): [`start`] opens the first segment and spawns it; the
//! thread drains the control thread's ring and the API log, encodes each record and writes it,
//! rotating ([`super::rotation`]) and recovering from write errors as it goes. [`Recorder`] is
//! the handle that finishes it. Part of the writing side: it never reads a recording back.

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mcap::records::{MessageHeader, Metadata};

use super::config::{RecorderConfig, RecorderError, RecorderStats, THREAD_NAME, validate};
use super::encode::{Encoder, encode_api, identity_metadata};
use super::output::{FileOpener, Opener};
use super::rotation::{Segment, apply_retention, open_next_free, open_segment, segment_path};
use super::schema::{
    ChannelIndex, ChannelSpec, DEVICE_AXIS_KEY, DEVICE_METADATA_NAME, N_CHANNELS, one_axis_channels, robot_channels,
    robot_keys,
};
use super::sink::{ApiLog, ApiRecord, RecordSink, Shared, api_queue};
use crate::telemetry::{DeviceRole, Event, EventKind, IdentityRecord, Record};

/// How long the recorder thread sleeps when the ring is empty.
const IDLE_SLEEP: Duration = Duration::from_millis(1);

/// The handle that owns the recorder thread. Dropping it finishes the file, best effort.
#[derive(Debug)]
pub struct Recorder {
    running: Option<Running>,
    shared: Arc<Shared>,
    api_log: ApiLog,
}

#[derive(Debug)]
struct Running {
    stop: Arc<AtomicBool>,
    thread: JoinHandle<Result<RecorderStats, RecorderError>>,
}

impl Recorder {
    /// The request log for the API thread (`/api/requests`).
    pub fn api_log(&self) -> ApiLog {
        self.api_log.clone()
    }

    /// Stops the thread after it has written everything still queued, finishes the current
    /// segment and returns the counts, or the error that keeps the recorder from writing now
    /// (a failure it recovered from is only counted in [`RecorderStats::failures`]).
    pub fn finish(mut self) -> Result<RecorderStats, RecorderError> {
        match self.running.take() {
            Some(running) => running.finish(),
            // `running` is only taken here and in Drop, and both consume the Recorder.
            None => Err(RecorderError::ThreadPanicked),
        }
    }

    /// Whether the recorder cannot write now (an I/O error it has not recovered from yet).
    pub fn write_failed(&self) -> bool {
        self.shared.failed.load(Ordering::Relaxed)
    }

    /// Segment files opened so far.
    pub fn files(&self) -> u64 {
        self.shared.files.load(Ordering::Relaxed)
    }
}

impl Running {
    fn finish(self) -> Result<RecorderStats, RecorderError> {
        self.stop.store(true, Ordering::Release);
        self.thread.thread().unpark();
        self.thread.join().map_err(|_| RecorderError::ThreadPanicked)?
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if let Some(running) = self.running.take()
            && let Err(err) = running.finish()
        {
            tracing::warn!(error = %err, "recording was not finished cleanly");
        }
    }
}

/// Opens the recording's first segment, writes the header, the `tandem` metadata, the schemas
/// and channels, and starts the `tandem-recorder` thread.
pub fn start(cfg: RecorderConfig, metadata: &[(&str, &str)]) -> Result<(RecordSink, Recorder), RecorderError> {
    start_with(FileOpener, cfg, metadata)
}

pub(super) fn start_with<O: Opener>(
    opener: O,
    cfg: RecorderConfig,
    metadata: &[(&str, &str)],
) -> Result<(RecordSink, Recorder), RecorderError> {
    let metadata: BTreeMap<String, String> = metadata.iter().map(|&(k, v)| (k.to_owned(), v.to_owned())).collect();
    let capacity = cfg.queue_capacity;
    let (mut sinks, recorder) = start_layout(opener, cfg, metadata, Layout::one_axis(), &[capacity])?;
    match sinks.pop() {
        Some(sink) => Ok((sink, recorder)),
        None => Err(RecorderError::InvalidConfig("no sink")),
    }
}

/// Where a robot's records go: its buses (each with its SocketCAN interface, `None` for the
/// embedded emulator) and its axes (each with the index of its bus and its one-axis config
/// text), in config order. Names must be plain (letters, digits, `_`, `-`), as the robot config
/// makes them.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RobotLayout {
    pub buses: Vec<BusLayout>,
    pub axes: Vec<AxisLayout>,
}

/// One bus of a [`RobotLayout`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BusLayout {
    pub name: String,
    /// The SocketCAN interface; `None` on the embedded emulator.
    pub interface: Option<String>,
}

/// One axis of a [`RobotLayout`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AxisLayout {
    pub name: String,
    /// Index of its bus in [`RobotLayout::buses`].
    pub bus: usize,
    /// Its effective one-axis config, verbatim (`axis.<name>.config_toml`).
    pub config_toml: String,
}

/// The records of one robot recording's sinks: every bus's frames (fed by
/// `BusGroup::with_bus_recorder`) and every axis's own records (its runner's `with_recorder`).
#[derive(Debug)]
pub struct RobotSinks {
    /// One per bus, in [`RobotLayout::buses`] order.
    pub buses: Vec<RecordSink>,
    /// One per axis, in [`RobotLayout::axes`] order.
    pub axes: Vec<RecordSink>,
}

/// Opens a robot's recording: one file (segments as [`start`]'s) for every bus and axis, with
/// the layout's topics (`/<bus>/can/frames`, `/<axis>/control/cycle`, `/<axis>/events`,
/// `/<axis>/commands`, `/<axis>/can/send_errors`, the recorder's `/events`, `/api/requests`) and
/// the layout in the `tandem` metadata beside `metadata` (which should hold `robot_toml`,
/// `config_source`, `version`, `clock` and `robot_on_fault`). One `tandem-recorder` thread
/// drains every sink. Each bus sink's ring has `cfg.queue_capacity` records, each axis's a
/// quarter of it (at least 1024): the frames are the bulk.
pub fn start_robot(
    cfg: RecorderConfig,
    metadata: &[(&str, &str)],
    layout: &RobotLayout,
) -> Result<(RobotSinks, Recorder), RecorderError> {
    let mut meta: BTreeMap<String, String> = metadata.iter().map(|&(k, v)| (k.to_owned(), v.to_owned())).collect();
    let plain = |n: &str| !n.is_empty() && n.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    if layout.axes.is_empty()
        || !layout.buses.iter().map(|b| b.name.as_str()).chain(layout.axes.iter().map(|a| a.name.as_str())).all(plain)
        || layout.axes.iter().any(|a| a.bus >= layout.buses.len())
    {
        return Err(RecorderError::InvalidConfig("a robot layout needs axes with plain names on its buses"));
    }
    let join = |v: Vec<&str>| v.join(",");
    meta.insert(robot_keys::LAYOUT.to_owned(), "robot".to_owned());
    meta.insert(robot_keys::BUSES.to_owned(), join(layout.buses.iter().map(|b| b.name.as_str()).collect()));
    meta.insert(robot_keys::AXES.to_owned(), join(layout.axes.iter().map(|a| a.name.as_str()).collect()));
    for b in &layout.buses {
        if let Some(i) = &b.interface {
            meta.insert(robot_keys::bus_interface(&b.name), i.clone());
        }
    }
    for a in &layout.axes {
        meta.insert(robot_keys::axis_bus(&a.name), layout.buses[a.bus].name.clone());
        meta.insert(robot_keys::axis_config(&a.name), a.config_toml.clone());
    }
    let robot = Layout::robot(layout)?;
    let axis_capacity = (cfg.queue_capacity / 4).max(1024);
    let capacities: Vec<usize> = std::iter::repeat_n(cfg.queue_capacity, layout.buses.len())
        .chain(std::iter::repeat_n(axis_capacity, layout.axes.len()))
        .collect();
    let (mut sinks, recorder) = start_layout(FileOpener, cfg, meta, robot, &capacities)?;
    let axes = sinks.split_off(layout.buses.len());
    Ok((RobotSinks { buses: sinks, axes }, recorder))
}

/// Which channel each source's records go to.
#[derive(Debug, Clone)]
struct Route {
    /// The channel (index into the file's channels) of each kind of record.
    slots: [usize; N_CHANNELS],
    /// Pairs added to this source's `tandem.device` records (`axis` in a robot file).
    identity: Vec<(String, String)>,
}

/// A file's channels and where each source's records go.
#[derive(Debug, Clone)]
struct Layout {
    channels: Vec<ChannelSpec>,
    /// One per sink, in the order the sinks are made; then the recorder's own.
    routes: Vec<Route>,
    /// The route of the recorder's own events (`recording_failed`, `recording_resumed`).
    recorder: usize,
    /// The channel of `/api/requests`.
    api: usize,
}

impl Layout {
    fn one_axis() -> Self {
        let channels = one_axis_channels();
        let slots = std::array::from_fn(|i| i);
        Self {
            channels,
            routes: vec![Route { slots, identity: Vec::new() }],
            recorder: 0,
            api: ChannelIndex::Api as usize,
        }
    }

    fn robot(layout: &RobotLayout) -> Result<Self, RecorderError> {
        let buses: Vec<&str> = layout.buses.iter().map(|b| b.name.as_str()).collect();
        let axes: Vec<&str> = layout.axes.iter().map(|a| a.name.as_str()).collect();
        let channels = robot_channels(&buses, &axes)
            .map_err(|_| RecorderError::InvalidConfig("two topics of the robot layout would be the same"))?;
        let nb = buses.len();
        let axis_slot = |a: usize, kind: ChannelIndex| -> usize {
            match kind {
                ChannelIndex::Frames => layout.axes[a].bus,
                ChannelIndex::Cycle => nb + 4 * a,
                ChannelIndex::Events => nb + 4 * a + 1,
                ChannelIndex::Commands => nb + 4 * a + 2,
                ChannelIndex::SendErrors => nb + 4 * a + 3,
                ChannelIndex::Api => nb + 4 * axes.len() + 1,
            }
        };
        let recorder_events = nb + 4 * axes.len();
        let mut routes = Vec::with_capacity(nb + axes.len() + 1);
        for b in 0..nb {
            // A bus sink holds frames only; anything else would go to its first axis.
            let first = layout.axes.iter().position(|a| a.bus == b).unwrap_or(0);
            let mut slots: [usize; N_CHANNELS] = std::array::from_fn(|k| axis_slot(first, ChannelIndex::ALL[k]));
            slots[ChannelIndex::Frames as usize] = b;
            routes.push(Route { slots, identity: Vec::new() });
        }
        for (a, axis) in layout.axes.iter().enumerate() {
            let slots = std::array::from_fn(|k| axis_slot(a, ChannelIndex::ALL[k]));
            routes.push(Route { slots, identity: vec![(DEVICE_AXIS_KEY.to_owned(), axis.name.clone())] });
        }
        let mut slots: [usize; N_CHANNELS] = std::array::from_fn(|k| axis_slot(0, ChannelIndex::ALL[k]));
        slots[ChannelIndex::Events as usize] = recorder_events;
        routes.push(Route { slots, identity: Vec::new() });
        let recorder = routes.len() - 1;
        Ok(Self { channels, routes, recorder, api: recorder_events + 1 })
    }
}

/// Opens the first segment of a file with `layout`'s channels and starts the thread draining a
/// sink per `capacities` entry (route `i` for sink `i`).
fn start_layout<O: Opener>(
    mut opener: O,
    cfg: RecorderConfig,
    metadata: BTreeMap<String, String>,
    layout: Layout,
    capacities: &[usize],
) -> Result<(Vec<RecordSink>, Recorder), RecorderError> {
    validate(&cfg)?;
    for &c in capacities {
        validate(&RecorderConfig { queue_capacity: c, ..cfg.clone() })?;
    }
    let segment = open_segment(&mut opener, &cfg, &metadata, &layout.channels, 0)?;

    let (producers, consumers): (Vec<_>, Vec<_>) = capacities.iter().map(|&c| rtrb::RingBuffer::new(c)).unzip();
    let (api_log, api_consumer) = api_queue();
    let shared = Arc::new(Shared::default());
    shared.files.store(1, Ordering::Relaxed);
    let stop = Arc::new(AtomicBool::new(false));

    let worker = Worker {
        cfg,
        opener,
        metadata,
        segment: Some(segment),
        next_index: 1,
        finished: VecDeque::new(),
        sequences: vec![0; layout.channels.len()],
        layout,
        encoder: Encoder::default(),
        buf: Vec::with_capacity(4096),
        stats: RecorderStats { files: 1, ..RecorderStats::default() },
        failure: None,
        shared: Arc::clone(&shared),
        last_was_cycle: false,
        devices: BTreeMap::new(),
    };
    let thread = {
        let stop = Arc::clone(&stop);
        std::thread::Builder::new()
            .name(THREAD_NAME.to_owned())
            .spawn(move || worker.run(consumers, api_consumer, &stop))
            .map_err(RecorderError::Spawn)?
    };

    let sinks = producers.into_iter().map(|p| RecordSink::new(p, Arc::clone(&shared))).collect();
    Ok((sinks, Recorder { running: Some(Running { stop, thread }), shared, api_log }))
}

/// Why the recorder is not writing, since when.
struct Failure {
    error: RecorderError,
    errno: i32,
    /// Log time of the record that could not be written.
    at_ns: u64,
    /// `stats.lost` when it failed.
    lost_before: u64,
    retry_at: Instant,
}

/// The recorder thread's state.
struct Worker<O: Opener> {
    cfg: RecorderConfig,
    opener: O,
    metadata: BTreeMap<String, String>,
    /// The segment being written; `None` while a failure keeps the recorder from writing.
    segment: Option<Segment<O::Out>>,
    next_index: u64,
    /// Finished (or abandoned) segments of this recording, oldest first, with their sizes.
    finished: VecDeque<(PathBuf, u64)>,
    /// Last sequence number used on each channel; continues across segments.
    sequences: Vec<u32>,
    layout: Layout,
    encoder: Encoder,
    buf: Vec<u8>,
    stats: RecorderStats,
    failure: Option<Failure>,
    shared: Arc<Shared>,
    /// The last record written was a cycle record: a segment may end here.
    last_was_cycle: bool,
    /// The latest `tandem.device` record of each device, written again at the start of every
    /// later segment, so each segment names the devices it was recorded with.
    devices: BTreeMap<(usize, DeviceRole), Metadata>,
}

impl<O: Opener> Worker<O> {
    fn run(
        mut self,
        mut consumers: Vec<rtrb::Consumer<Record>>,
        mut api: rtrb::Consumer<ApiRecord>,
        stop: &AtomicBool,
    ) -> Result<RecorderStats, RecorderError> {
        loop {
            // Read the flag before counting what is queued: whatever was pushed before finish()
            // set it is in the ring by now, so the last pass takes it. Each pass takes only what
            // was queued when it began, so a producer that keeps pushing cannot hold off finish().
            let stopping = stop.load(Ordering::Acquire);
            let mut queued = 0;
            for (source, consumer) in consumers.iter_mut().enumerate() {
                let n = consumer.slots();
                queued += n;
                for _ in 0..n {
                    match consumer.pop() {
                        Ok(record) => self.write(source, &record),
                        Err(_) => break,
                    }
                }
            }
            let api_queued = api.slots();
            for _ in 0..api_queued {
                match api.pop() {
                    Ok(a) => self.write_api(&a),
                    Err(_) => break,
                }
            }
            let queued = queued + api_queued;
            if stopping {
                break;
            }
            if queued == 0 {
                std::thread::park_timeout(IDLE_SLEEP);
            }
        }
        self.stats.dropped = self.shared.dropped.load(Ordering::Relaxed);
        self.finish()
    }

    fn write(&mut self, source: usize, record: &Record) {
        if let Record::Identity(r) = record {
            return self.write_identity(source, r);
        }
        let t_ns = record_time(record);
        if !self.admit(t_ns) {
            return;
        }
        self.last_was_cycle = matches!(record, Record::Cycle(_));
        if let Err(err) = self.write_record(source, record) {
            self.fail(err, t_ns);
            self.stats.lost += 1;
            self.shared.lost.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// A device's identity: a `tandem.device` Metadata record in the open segment (MCAP allows
    /// them anywhere in the data section; the writer closes the chunk before it), kept for the
    /// segments that follow.
    fn write_identity(&mut self, source: usize, r: &IdentityRecord) {
        let mut pairs = identity_metadata(r);
        if let Some(route) = self.layout.routes.get(source) {
            pairs.extend(route.identity.iter().cloned());
        }
        let meta = Metadata { name: DEVICE_METADATA_NAME.to_owned(), metadata: pairs };
        if self.admit(r.t_ns)
            && let Err(err) = self.write_metadata(&meta)
        {
            self.fail(err, r.t_ns);
            self.stats.lost += 1;
            self.shared.lost.fetch_add(1, Ordering::Relaxed);
        }
        // After the write: a segment this admit opened has the earlier ones already.
        self.devices.insert((source, r.identity.role), meta);
    }

    fn write_metadata(&mut self, meta: &Metadata) -> Result<(), RecorderError> {
        let Some(seg) = self.segment.as_mut() else { return Ok(()) };
        let messages = self.stats.messages;
        seg.writer.write_metadata(meta).map_err(|source| RecorderError::Write {
            path: seg.path.clone(),
            messages,
            source,
        })
    }

    /// One API request from the API thread's queue, through the same segments.
    fn write_api(&mut self, a: &ApiRecord) {
        if !self.admit(a.t_ns) {
            return;
        }
        let result = match self.segment.as_ref() {
            None => Ok(()),
            Some(seg) => {
                self.buf.clear();
                let path = seg.path.clone();
                encode_api(a, &mut self.buf)
                    .map_err(|source| RecorderError::Encode { path, source })
                    .and_then(|()| self.put(self.layout.api, ChannelIndex::Api, a.t_ns))
            }
        };
        if let Err(err) = result {
            self.fail(err, a.t_ns);
            self.stats.lost += 1;
            self.shared.lost.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Resumes or rotates as due before a message at `t_ns`; false if there is no segment to
    /// write it to (it is counted as lost).
    fn admit(&mut self, t_ns: u64) -> bool {
        if self.segment.is_none() {
            self.try_resume(t_ns);
        }
        if self.segment.is_none() {
            self.stats.lost += 1;
            self.shared.lost.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        // A segment ends after a cycle record, so each starts with a cycle's frames and spans
        // [start, start + rotate_s); if no cycle record comes (bring-up), twice the limit ends
        // it anywhere.
        if (self.last_was_cycle && self.rotation_due(t_ns, 1)) || self.rotation_due(t_ns, 2) {
            self.rotate(t_ns);
            if self.segment.is_none() {
                self.stats.lost += 1;
                self.shared.lost.fetch_add(1, Ordering::Relaxed);
                return false;
            }
        }
        true
    }

    /// Encodes and writes one record to the open segment.
    fn write_record(&mut self, source: usize, record: &Record) -> Result<(), RecorderError> {
        let Some(seg) = self.segment.as_mut() else { return Ok(()) };
        let encoded = self
            .encoder
            .encode(record, &mut self.buf)
            .map_err(|source| RecorderError::Encode { path: seg.path.clone(), source })?;
        match encoded {
            Some((kind, t_ns)) => {
                let route = self.layout.routes.get(source).unwrap_or(&self.layout.routes[self.layout.recorder]);
                self.put(route.slots[kind as usize], kind, t_ns)
            }
            None => Ok(()),
        }
    }

    /// Writes the message in `self.buf` (a record of `kind`) on channel `i` of the layout to
    /// the open segment.
    fn put(&mut self, i: usize, kind: ChannelIndex, t_ns: u64) -> Result<(), RecorderError> {
        let Some(seg) = self.segment.as_mut() else { return Ok(()) };
        let sequence = self.sequences[i].wrapping_add(1);
        let header = MessageHeader { channel_id: seg.channel_ids[i], sequence, log_time: t_ns, publish_time: t_ns };
        seg.writer.write_to_known_channel(&header, &self.buf).map_err(|source| RecorderError::Write {
            path: seg.path.clone(),
            messages: self.stats.messages,
            source,
        })?;
        self.sequences[i] = sequence;
        seg.first_t_ns.get_or_insert(t_ns);
        seg.counts.per[i] += 1;
        self.stats.messages += 1;
        let count = match kind {
            ChannelIndex::Frames => &mut self.stats.frames,
            ChannelIndex::Cycle => &mut self.stats.cycles,
            ChannelIndex::Events => &mut self.stats.events,
            ChannelIndex::Commands => &mut self.stats.commands,
            ChannelIndex::SendErrors => &mut self.stats.send_errors,
            ChannelIndex::Api => &mut self.stats.api_requests,
        };
        *count += 1;
        Ok(())
    }

    fn rotation_due(&self, t_ns: u64, factor: u64) -> bool {
        self.segment.as_ref().is_some_and(|seg| seg.rotation_due(&self.cfg, t_ns, factor))
    }

    /// Finishes the current segment and opens the next; then applies the retention limits.
    fn rotate(&mut self, t_ns: u64) {
        let Some(seg) = self.segment.take() else { return };
        match self.close_segment(seg, true) {
            Ok(()) => {}
            Err(err) => return self.fail(err, t_ns),
        }
        self.open_next(t_ns);
    }

    fn open_next(&mut self, t_ns: u64) {
        match open_next_free(&mut self.opener, &self.cfg, &self.metadata, &self.layout.channels, &mut self.next_index) {
            Ok(seg) => {
                let current = seg.bytes.load(Ordering::Relaxed);
                self.segment = Some(seg);
                self.stats.files += 1;
                self.shared.files.fetch_add(1, Ordering::Relaxed);
                apply_retention(&self.cfg, &mut self.opener, &mut self.finished, Some(current));
                let devices: Vec<Metadata> = self.devices.values().cloned().collect();
                for meta in &devices {
                    if let Err(err) = self.write_metadata(meta) {
                        return self.fail(err, t_ns);
                    }
                }
            }
            Err(err) => {
                // Created, but the header did not go in: ours, with part of a header.
                if let RecorderError::Start { path, .. } = &err {
                    let size = std::fs::metadata(path).map_or(0, |m| m.len());
                    self.finished.push_back((path.clone(), size));
                }
                self.fail(err, t_ns);
            }
        }
    }

    /// Closes `seg` ([`Segment::close`]) and counts it among the finished segments.
    fn close_segment(&mut self, seg: Segment<O::Out>, soon: bool) -> Result<(), RecorderError> {
        let dropped = self.shared.dropped.load(Ordering::Relaxed);
        let (path, size, result) = seg.close(dropped, self.stats.lost, self.stats.messages, soon);
        self.finished.push_back((path, size));
        self.stats.bytes += size;
        result
    }

    /// A write failed: abandon the segment (what reached the disk stays readable up to its last
    /// complete chunk), raise the flag and wait for the retry.
    fn fail(&mut self, err: RecorderError, t_ns: u64) {
        let errno = err.errno().unwrap_or(0);
        if let Some(seg) = self.segment.take() {
            let size = seg.bytes.load(Ordering::Relaxed);
            self.stats.bytes += size;
            self.finished.push_back((seg.path.clone(), size));
            // Dropping the writer tries to finish the file and ignores what fails.
            drop(seg);
        }
        self.shared.last_errno.store(errno, Ordering::Relaxed);
        self.shared.failed.store(true, Ordering::Relaxed);
        let retry_at = Instant::now() + self.cfg.retry;
        if let Some(f) = self.failure.as_mut() {
            // A retry that failed again: still the same outage.
            f.retry_at = retry_at;
            return;
        }
        tracing::warn!("recording stopped: {err}; retrying every {:?}", self.cfg.retry);
        self.stats.failures += 1;
        self.shared.failures.fetch_add(1, Ordering::Relaxed);
        self.failure = Some(Failure { error: err, errno, at_ns: t_ns, lost_before: self.stats.lost, retry_at });
    }

    /// After a failure, once the retry time has come and the file system has room: a new
    /// segment, starting with the events that tell what happened.
    fn try_resume(&mut self, t_ns: u64) {
        let Some(f) = self.failure.as_mut() else { return };
        let now = Instant::now();
        if now < f.retry_at {
            return;
        }
        f.retry_at = now + self.cfg.retry;
        let next = segment_path(&self.cfg.path, self.next_index, self.cfg.rotates());
        if self.opener.free_bytes(&next).is_some_and(|free| free < self.cfg.resume_free_bytes) {
            return;
        }
        self.open_next(t_ns);
        if self.segment.is_none() {
            return;
        }
        let Some((at_ns, errno, lost_before)) = self.failure.as_ref().map(|f| (f.at_ns, f.errno, f.lost_before)) else {
            return;
        };
        let lost = self.stats.lost - lost_before;
        let events = [
            Record::Event(Event { t_ns: at_ns, kind: EventKind::RecordingFailed { errno } }),
            Record::Event(Event { t_ns, kind: EventKind::RecordingResumed { lost } }),
        ];
        let mut result = Ok(());
        let recorder = self.layout.recorder;
        for e in &events {
            result = result.and_then(|()| self.write_record(recorder, e));
        }
        // Make sure the space is really there: the header and these events reach the disk now.
        if let Some(seg) = self.segment.as_mut()
            && result.is_ok()
        {
            let messages = self.stats.messages;
            result =
                seg.writer.flush().map_err(|source| RecorderError::Write { path: seg.path.clone(), messages, source });
        }
        match result {
            Ok(()) => {
                tracing::info!("recording resumed after {lost} records were lost");
                self.failure = None;
                self.shared.failed.store(false, Ordering::Relaxed);
            }
            Err(err) => self.fail(err, t_ns),
        }
    }

    fn finish(mut self) -> Result<RecorderStats, RecorderError> {
        match self.segment.take() {
            Some(seg) => {
                self.close_segment(seg, false)?;
                Ok(self.stats)
            }
            None => match self.failure.take() {
                Some(f) => Err(f.error),
                None => Ok(self.stats),
            },
        }
    }
}

pub(super) fn record_time(r: &Record) -> u64 {
    match r {
        Record::Frame(f) => f.t_ns,
        Record::Cycle(c) => c.t_ns,
        Record::Event(e) => e.t_ns,
        Record::Command(c) => c.t_ns,
        Record::SendFailed(s) => s.t_ns,
        Record::Identity(i) => i.t_ns,
    }
}

#[cfg(test)]
// The workspace warns on unwrap/expect; a failing unwrap is how a test fails.
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use std::io::{self, Seek, Write};
    use std::path::Path;

    use mcap::McapError;

    use super::*;
    use crate::recording::output::Output;
    use crate::recording::samples::{remove_quietly, sample_records, temp_path};

    #[test]
    fn the_thread_is_named() {
        let path = temp_path("name");
        let (_sink, recorder) = start(RecorderConfig::new(&path), &[]).unwrap();
        let running = recorder.running.as_ref().unwrap();
        assert_eq!(running.thread.thread().name(), Some(THREAD_NAME));
        recorder.finish().unwrap();
        remove_quietly(&path);
    }

    #[test]
    fn rejects_a_zero_sized_config() {
        let path = temp_path("bad-config");
        for cfg in [
            RecorderConfig { queue_capacity: 0, ..RecorderConfig::new(&path) },
            RecorderConfig { queue_capacity: usize::MAX, ..RecorderConfig::new(&path) },
            RecorderConfig { chunk_size_bytes: 0, ..RecorderConfig::new(&path) },
        ] {
            assert!(matches!(start(cfg, &[]), Err(RecorderError::InvalidConfig(_))));
        }
        assert!(!path.exists());
    }

    /// An in-memory stream whose writes fail once `fail` is set.
    struct FailingOutput {
        inner: io::Cursor<Vec<u8>>,
        fail: Arc<AtomicBool>,
    }

    impl Write for FailingOutput {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            if self.fail.load(Ordering::Relaxed) {
                return Err(io::Error::new(io::ErrorKind::StorageFull, "disk full"));
            }
            self.inner.write(buf)
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    impl Seek for FailingOutput {
        fn seek(&mut self, pos: io::SeekFrom) -> io::Result<u64> {
            self.inner.seek(pos)
        }
    }

    impl Output for FailingOutput {}

    /// Opens in-memory streams that all fail once `fail` is set.
    struct FailingOpener {
        fail: Arc<AtomicBool>,
    }

    impl Opener for FailingOpener {
        type Out = FailingOutput;
        fn open(&mut self, _path: &Path, _replace: bool) -> Result<FailingOutput, RecorderError> {
            Ok(FailingOutput { inner: io::Cursor::new(Vec::new()), fail: Arc::clone(&self.fail) })
        }
    }

    #[test]
    fn a_write_error_is_returned_and_the_queue_keeps_draining() {
        let fail = Arc::new(AtomicBool::new(false));
        let opener = FailingOpener { fail: Arc::clone(&fail) };
        let cfg = RecorderConfig {
            queue_capacity: 256,
            chunk_size_bytes: 512,
            compression: false,
            retry: Duration::from_millis(5),
            ..RecorderConfig::new("/nonexistent/failing.mcap")
        };
        let (mut sink, recorder) = start_with(opener, cfg, &[]).unwrap();
        fail.store(true, Ordering::Relaxed);

        let records = sample_records(200);
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        // Keep feeding until the thread notices the failure.
        while !recorder.write_failed() {
            assert!(std::time::Instant::now() < deadline, "no write error seen");
            for &r in &records {
                sink.push(r);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        // After the failure the thread still empties the ring: waiting for it to drain between
        // bursts means nothing is dropped.
        let dropped_before = sink.dropped();
        for _ in 0..20 {
            for &r in &records {
                sink.push(r);
            }
            while sink.producer.slots() < 256 {
                assert!(std::time::Instant::now() < deadline, "ring not drained");
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        assert_eq!(sink.dropped(), dropped_before);
        match recorder.finish() {
            Err(RecorderError::Write { source, .. }) => {
                assert!(matches!(source, McapError::Io(_)), "{source:?}")
            }
            other => panic!("expected a write error, got {other:?}"),
        }
    }
}
